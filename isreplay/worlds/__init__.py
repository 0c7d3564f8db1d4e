"""The worlds of the thesis as Gymnasium environments (``shared/worlds.md``).

Every world but the robot collision world (continuous positions) is a
:class:`FiniteWorldEnv` running a :class:`FiniteModel` (those are :data:`FINITE_WORLDS`);
all are registered with Gymnasium under the ``isreplay/`` namespace at import. :func:`make_env` builds a
registered world, a user's own (``"module:callable"``, ``"path/to/file.py:callable"``) or
a world of another package (gymnasium's ``"module:EnvId"``), reads integer grids as one
discrete observation (:mod:`isreplay.worlds.grid`) and optionally adds external memory;
:func:`finite_model` and :func:`reward_sources` read what exact evaluation and the data
layer need through any Gymnasium wrappers (Gymnasium's toy-text worlds through their
table ``P``, :mod:`isreplay.worlds.toytext`); :func:`registered_worlds` lists the ids
that can be made.
"""

from __future__ import annotations

import difflib
import importlib.util
import re
import warnings
from typing import Any

import gymnasium
from gymnasium import spaces

from isreplay.errors import WorldError
from isreplay.worlds.cooperate import CooperateEnv, cooperate_model
from isreplay.worlds.grid import GRID_MODES, GridObservation, decode_grid, encode_grid, grid_info, wants_grid
from isreplay.worlds.leftright import LeftRightEnv, LeftRightFullEnv, leftright_model
from isreplay.worlds.loadunload import BlindLoadUnloadEnv, LoadUnloadEnv, loadunload_model
from isreplay.worlds.loading import load_module, split_reference
from isreplay.worlds.memory import ExternalMemory, external_memory_model
from isreplay.worlds.model import FiniteModel, FiniteWorldEnv, deterministic_model
from isreplay.worlds.robot import RobotCollisionEnv
from isreplay.worlds.toytext import has_table, toytext_model

#: Registered world id → one-line description.
WORLDS: dict[str, str] = {
    "isreplay/LeftRight-v0": "left-right world, 8 cells, observes its half; T=100 (thesis §2.7)",
    "isreplay/LeftRightFull-v0": "left-right world observing its cell; T=100 (thesis §3.2.2)",
    "isreplay/LoadUnload-v0": "load-unload, 5 cells, hidden load; optimum 13 deliveries in T=100 (thesis §3.1.4)",
    "isreplay/BlindLoadUnload-v0": "blind load-unload, 3 cells, one observation; optimum 25 in T=100 (thesis fig 3.3)",
    "isreplay/Cooperate-v0": "cooperate world, two reward sources, T=20 (thesis §4.2.3)",
    "isreplay/RobotCollision-v0": "robot collision world, continuous (x, y), goal vs collisions, T=20 (thesis §4.3.2)",
    "isreplay/Tiger-v0": "tiger problem, noisy POMDP, listen -1 or open +10/-100; T=10 (Kaelbling et al. 1998)",
    "isreplay/Market-v0": "market-maker, basic model: one quote, profit at the close; kwargs noise, observation (thesis §5.2)",
    "isreplay/MarketSpread-v0": "market-maker, spread model: bid/ask with reflex, sources profit and spread (thesis §5.3)",
}

#: The registered worlds with a finite model (``finite_model`` and exact evaluation work).
FINITE_WORLDS: tuple[str, ...] = (
    "isreplay/LeftRight-v0",
    "isreplay/LeftRightFull-v0",
    "isreplay/LoadUnload-v0",
    "isreplay/BlindLoadUnload-v0",
    "isreplay/Cooperate-v0",
    "isreplay/Tiger-v0",
)

_ENTRY_POINTS: dict[str, str] = {
    "isreplay/LeftRight-v0": "isreplay.worlds.leftright:LeftRightEnv",
    "isreplay/LeftRightFull-v0": "isreplay.worlds.leftright:LeftRightFullEnv",
    "isreplay/LoadUnload-v0": "isreplay.worlds.loadunload:LoadUnloadEnv",
    "isreplay/BlindLoadUnload-v0": "isreplay.worlds.loadunload:BlindLoadUnloadEnv",
    "isreplay/Cooperate-v0": "isreplay.worlds.cooperate:CooperateEnv",
    "isreplay/RobotCollision-v0": "isreplay.worlds.robot:RobotCollisionEnv",
    "isreplay/Tiger-v0": "isreplay.worlds.tiger:TigerEnv",
    "isreplay/Market-v0": "isreplay.worlds.market:MarketEnv",
    "isreplay/MarketSpread-v0": "isreplay.worlds.market:MarketSpreadEnv",
}


def register_worlds() -> None:
    """Register every world of :data:`WORLDS` with Gymnasium (idempotent).

    The worlds truncate themselves, so no ``TimeLimit`` is added; the passive checker
    is disabled because it warns on every vector reward.
    """
    for env_id, entry_point in _ENTRY_POINTS.items():
        if env_id in gymnasium.envs.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=entry_point,
            max_episode_steps=None,
            disable_env_checker=True,
            nondeterministic=False,
        )


#: Packages whose import registers Gymnasium worlds. Those installed are imported by
#: :func:`registered_worlds` (``all=True``) and before giving up on an unknown bare id,
#: so that e.g. ``deep-sea-treasure-v0`` is found once ``mo-gymnasium`` is installed.
WORLD_PACKAGES: tuple[str, ...] = (
    "mo_gymnasium",
    "minigrid",
    "miniworld",
    "ale_py",
    "shimmy",
    "highway_env",
    "gymnasium_robotics",
)

#: Packages imported with isreplay itself: their ids need no ``module:`` prefix.
_BUILTIN_PACKAGES = ("gymnasium", "isreplay")

_IMPORTED_PACKAGES: dict[str, str | None] = {}  # package → None (imported) or why not


def import_world_packages() -> dict[str, str | None]:
    """Import every installed package of :data:`WORLD_PACKAGES` (once per process).

    Returns package → ``None`` where it was imported, or the reason it was not
    (``"not installed"``, or the error its import raised).
    """
    for package in WORLD_PACKAGES:
        if package in _IMPORTED_PACKAGES:
            continue
        if importlib.util.find_spec(package) is None:
            _IMPORTED_PACKAGES[package] = "not installed"
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                importlib.import_module(package)
        except Exception as e:  # a broken optional package must not break isreplay
            _IMPORTED_PACKAGES[package] = f"{type(e).__name__}: {e}"
        else:
            _IMPORTED_PACKAGES[package] = None
    return dict(_IMPORTED_PACKAGES)


def _entry_package(spec: Any) -> str:
    """The top-level package of a registry entry's entry point."""
    entry = spec.entry_point
    module = entry.partition(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", "") or ""
    return module.split(".")[0] or "?"


def registered_worlds(all: bool = False) -> list[dict[str, Any]]:
    """The worlds :func:`make_env` can build, for ``isreplay envs`` (``--all``).

    Without ``all``: isreplay's own worlds (:data:`WORLDS`). With ``all``: every id in
    Gymnasium's registry once the installed :data:`WORLD_PACKAGES` are imported. Each
    entry is ``{"id", "package", "description", "max_episode_steps"}``, where ``id`` is
    what to type: ``"mo_gymnasium:deep-sea-treasure-v0"`` (gymnasium's ``module:EnvId``
    form) for a package that isreplay does not import itself, the bare id otherwise.
    Sorted by package, then id.
    """
    if not all:
        return [
            {"id": env_id, "package": "isreplay", "description": text,
             "max_episode_steps": None}
            for env_id, text in WORLDS.items()
        ]
    import_world_packages()
    rows = []
    for env_id, spec in gymnasium.envs.registry.items():
        package = _entry_package(spec)
        typed = env_id if package in _BUILTIN_PACKAGES or package == "?" else f"{package}:{env_id}"
        entry = spec.entry_point if isinstance(spec.entry_point, str) else getattr(spec.entry_point, "__qualname__", "?")
        rows.append({
            "id": typed,
            "package": package,
            "description": WORLDS.get(env_id, entry),
            "max_episode_steps": spec.max_episode_steps,
        })
    return sorted(rows, key=lambda r: (r["package"] != "isreplay", r["package"], r["id"]))


_GYM_SUGGESTION = re.compile(r"\s*Did you mean: `[^`]*`\?")


def _unknown_id_message(env_id: str, gym_message: str) -> str:
    """Gymnasium's message, with its suggestion replaced by close registered ids (typeable)."""
    gym_message = _GYM_SUGGESTION.sub("", gym_message).strip().rstrip(".")
    lookup: dict[str, str] = {}
    for known_id in list(gymnasium.envs.registry):
        lookup.setdefault(known_id.lower(), known_id)
        lookup.setdefault(known_id.split("/")[-1].lower(), known_id)
    matches = difflib.get_close_matches(env_id.lower(), list(lookup), n=5, cutoff=0.6)
    close = list(dict.fromkeys(lookup[m] for m in matches))[:3]
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return (
        f"unknown world {env_id!r}: {gym_message}{hint} (`isreplay envs --all` lists the registered ids; "
        "or give 'module:callable', 'path/to/file.py:callable' or 'module:EnvId')"
    )


def _gym_make(env_id: str, label: str, kwargs: dict[str, Any]) -> gymnasium.Env:
    """``gymnasium.make(env_id, **kwargs)`` with its errors as one-line :class:`WorldError`\\ s.

    Gymnasium's own message is kept: a deprecated id says which version replaces it.
    Warnings raised while making are shown only when the world is made. Gymnasium's
    passive environment checker is off (as ``mo_gymnasium.make`` has it): it warns on
    every vector reward, and isreplay checks what it stores itself.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env = gymnasium.make(env_id, **{"disable_env_checker": True, **kwargs})
        except gymnasium.error.DeprecatedEnv as e:
            raise WorldError(f"world {label!r}: {e}") from None
        except gymnasium.error.UnregisteredEnv as e:
            raise WorldError(_unknown_id_message(label, str(e))) from None
        except (TypeError, ValueError) as e:
            raise WorldError(f"world {label!r} rejected its arguments {kwargs}: {e}") from None
        except WorldError as e:
            raise WorldError(f"world {label!r}: {e}") from None
        except gymnasium.error.Error as e:
            raise WorldError(f"world {label!r} cannot be made: {e}") from None
        except ImportError as e:
            raise WorldError(f"world {label!r} cannot be made: it needs a package that is not installed ({e})") from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
    return env


def _make_from_reference(env_id: str, kwargs: dict[str, Any]) -> gymnasium.Env:
    """A world from ``module:callable``, ``path/to/file.py:callable`` or ``module:EnvId``."""
    left, attr, is_file = split_reference(env_id)
    if not left:
        raise WorldError(
            f"world {env_id!r} must be a registered id, 'module:callable', 'path/to/file.py:callable' or 'module:EnvId'"
        )
    try:
        module = load_module(left, is_file, WorldError)
    except WorldError as e:
        raise WorldError(f"world {env_id!r}: {e}") from None
    where = f"{left}:{attr}" if is_file else f"{left}.{attr}"
    factory = getattr(module, attr, None)
    if factory is None:
        if attr in gymnasium.envs.registry or not attr.isidentifier():
            return _gym_make(attr, env_id, kwargs)  # module:EnvId: importing the module registered it
        raise WorldError(
            f"world {env_id!r}: {'file' if is_file else 'module'} {left!r} has no attribute {attr!r}, "
            "and it is not a registered world id"
        )
    if not callable(factory):
        raise WorldError(f"world {env_id!r}: {where} is not callable")
    try:
        env = factory(**kwargs)
    except (TypeError, ValueError) as e:
        raise WorldError(f"world {env_id!r} rejected its arguments {kwargs}: {e}") from None
    except WorldError as e:
        raise WorldError(f"world {env_id!r}: {e}") from None
    if not isinstance(env, gymnasium.Env):
        raise WorldError(f"world {env_id!r}: {where}() returned {type(env).__name__}, not a gymnasium.Env")
    return env


def make_env(
    env_id: str,
    env_kwargs: dict | None = None,
    external_memory: int | None = None,
    grid: str = "discrete",
) -> gymnasium.Env:
    """Build a world: a registered Gymnasium id or a reference to a world in code.

    Args:
        env_id: one of
            * an id registered with Gymnasium: ``"isreplay/LoadUnload-v0"``,
              ``"FrozenLake-v1"`` (an id of an installed package of
              :data:`WORLD_PACKAGES` is found too: ``"deep-sea-treasure-v0"``);
            * ``"mypackage.worlds:make_world"``: a callable returning a ``gymnasium.Env``;
            * ``"path/to/world.py:make_world"``: the same in a Python file (see
              :mod:`isreplay.worlds.loading`);
            * gymnasium's ``"module:EnvId"``, e.g. ``"mo_gymnasium:deep-sea-treasure-v0"``:
              when ``EnvId`` is not an attribute of the module, the module is imported
              (which registers its worlds) and ``EnvId`` is made from the registry.
        env_kwargs: keyword arguments for the world's constructor (e.g. ``{"horizon": 50}``;
            for a registered id also ``gymnasium.make``'s, e.g. ``{"max_episode_steps": 50}``).
        external_memory: wrap the world in :class:`ExternalMemory` with this many
            memory states.
        grid: how to read an integer-grid observation (an integer ``Box`` with finite
            bounds, ``MultiDiscrete``, ``MultiBinary``, a ``Tuple`` of ``Discrete``):
            ``"discrete"`` (default) observes the row-major index of the coordinates
            through :class:`~isreplay.worlds.grid.GridObservation`; ``"box"`` keeps the
            world's own observation (for ``--features linear``). Grids of more than
            :data:`~isreplay.worlds.grid.MAX_GRID_CELLS` cells stay boxes.

    Raises:
        WorldError: unknown or deprecated id (with Gymnasium's message), unusable module,
            file or callable, arguments the constructor rejects, a return value that is
            not an environment, or external memory on a world without discrete
            observations and actions.
    """
    if not isinstance(env_id, str) or not env_id:
        raise WorldError(f"a world id must be a non-empty string, got {env_id!r}")
    if grid not in GRID_MODES:
        raise WorldError(f"Expect `grid` to be one of {', '.join(GRID_MODES)}, actually: {grid!r}")
    kwargs = dict(env_kwargs or {})
    if env_id in gymnasium.envs.registry:
        env = _gym_make(env_id, env_id, kwargs)
    elif ":" in env_id:
        env = _make_from_reference(env_id, kwargs)
    else:
        import_world_packages()  # a bare id of another installed package
        env = _gym_make(env_id, env_id, kwargs)
    if grid == "discrete" and wants_grid(env):
        env = GridObservation(env)
    if external_memory is not None:
        try:
            env = ExternalMemory(env, external_memory)
        except WorldError as e:
            raise WorldError(f"world {env_id!r}: {e}") from None
    return env


#: Source names of worlds that name their objectives only in their documentation
#: (MO-Gymnasium's "Reward Space" sections), by the unwrapped world's
#: ``"top-level package:class name"``. Used only when the count matches ``reward_space``.
KNOWN_REWARD_SOURCES: dict[str, tuple[str, ...]] = {
    "mo_gymnasium:DeepSeaTreasure": ("treasure", "time"),
    "mo_gymnasium:ResourceGathering": ("enemy", "gold", "diamond"),
    "mo_gymnasium:FourRoom": ("blue", "green", "red"),
    "mo_gymnasium:BreakableBottles": ("time", "bottles", "potential"),
    "mo_gymnasium:FishWood": ("wood", "fish"),
    "mo_gymnasium:Minecart": ("ore1", "ore2", "fuel"),
    "mo_gymnasium:MOLunarLander": ("landing", "shaping", "main_fuel", "side_fuel"),
}


def _reward_space(env: gymnasium.Env) -> Any:
    try:
        return env.get_wrapper_attr("reward_space")
    except AttributeError:
        return getattr(env.unwrapped, "reward_space", None)


def reward_sources(env: gymnasium.Env) -> tuple[str, ...]:
    """The names of the world's reward sources. The first rule that applies:

    1. the world's own ``reward_sources`` (read through wrappers); every isreplay world
       declares them;
    2. for a world that names its objectives only in its documentation, the names in
       :data:`KNOWN_REWARD_SOURCES` (MO-Gymnasium's deep-sea-treasure:
       ``("treasure", "time")``), when their count matches its ``reward_space``;
    3. from the shape ``(K,)`` of its ``reward_space`` (read through wrappers, else on
       ``env.unwrapped``, where MO-Gymnasium keeps it): ``("reward",)`` for K = 1,
       ``("reward0", ..., "reward{K-1}")`` for K > 1 (numbered like the reward vector's
       entries);
    4. a world without ``reward_space`` has one scalar source, ``("reward",)``.

    A store keeps the names it was made with in store.json, so this rule never renames
    the sources of an existing store.
    """
    try:
        names = env.get_wrapper_attr("reward_sources")
    except AttributeError:
        names = None
    if names is not None:
        names = (names,) if isinstance(names, str) else tuple(names)
        if not names or not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
            raise WorldError(f"world {env} declares bad reward_sources {list(names)}")
        return names
    space = _reward_space(env)
    if space is None:
        return ("reward",)
    shape = getattr(space, "shape", None) or ()
    k = 1 if len(shape) == 0 else int(shape[0])
    if len(shape) > 1 or k < 1:
        raise WorldError(f"world {env} has reward_space {space}; expected shape (K,)")
    base = type(env.unwrapped)
    known = KNOWN_REWARD_SOURCES.get(f"{base.__module__.split('.')[0]}:{base.__name__}")
    if known is not None and len(known) == k:
        return known
    return ("reward",) if k == 1 else tuple(f"reward{i}" for i in range(k))


def finite_model(env: gymnasium.Env) -> FiniteModel:
    """The :class:`FiniteModel` of a world (through wrappers), for exact evaluation.

    The first ``model()`` found from the outside in (an :class:`ExternalMemory`
    wrapper composes its memory with the model of the world inside it); else, for
    Gymnasium's toy-text worlds, the model read from the table ``env.unwrapped.P`` with
    the ``TimeLimit`` as the horizon (:func:`isreplay.worlds.toytext.toytext_model`).
    """
    e = env
    while True:
        if isinstance(e, ExternalMemory):
            return external_memory_model(finite_model(e.env), e.n_memory)
        model_fn = getattr(e, "model", None)
        if model_fn is not None:
            model = model_fn() if callable(model_fn) else model_fn
            if not isinstance(model, FiniteModel):
                raise WorldError(f"world {env}: model() returned {type(model).__name__}, not a FiniteModel")
            return model
        if not isinstance(e, gymnasium.Wrapper):
            break
        e = e.env
    if has_table(env):
        return toytext_model(env, reward_sources(env))
    raise WorldError(f"world {env} has no finite model (exact evaluation needs a `model()` method or a table `P`)")


def default_features(env: gymnasium.Env) -> str | None:
    """The name of the world's default Boltzmann feature map (through wrappers), or None."""
    try:
        return env.get_wrapper_attr("default_features")
    except AttributeError:
        return None


register_worlds()

__all__ = [
    "FINITE_WORLDS",
    "GRID_MODES",
    "KNOWN_REWARD_SOURCES",
    "WORLDS",
    "WORLD_PACKAGES",
    "BlindLoadUnloadEnv",
    "CooperateEnv",
    "ExternalMemory",
    "FiniteModel",
    "FiniteWorldEnv",
    "GridObservation",
    "LeftRightEnv",
    "LeftRightFullEnv",
    "LoadUnloadEnv",
    "RobotCollisionEnv",
    "cooperate_model",
    "decode_grid",
    "default_features",
    "deterministic_model",
    "encode_grid",
    "external_memory_model",
    "finite_model",
    "grid_info",
    "import_world_packages",
    "leftright_model",
    "loadunload_model",
    "make_env",
    "register_worlds",
    "registered_worlds",
    "reward_sources",
]
