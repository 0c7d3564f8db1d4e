"""The worlds of the thesis as Gymnasium environments (``shared/worlds.md``).

Every world but the robot collision world (continuous positions) is a
:class:`FiniteWorldEnv` running a :class:`FiniteModel` (those are :data:`FINITE_WORLDS`);
all are registered with Gymnasium under the ``isreplay/`` namespace at import. :func:`make_env` builds a
registered world or a user's own (``"module:callable"``), optionally with external
memory; :func:`finite_model` and :func:`reward_sources` read what exact evaluation and
the data layer need through any Gymnasium wrappers.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Any

import gymnasium
from gymnasium import spaces

from isreplay.errors import WorldError
from isreplay.worlds.cooperate import CooperateEnv, cooperate_model
from isreplay.worlds.leftright import LeftRightEnv, LeftRightFullEnv, leftright_model
from isreplay.worlds.loadunload import BlindLoadUnloadEnv, LoadUnloadEnv, loadunload_model
from isreplay.worlds.memory import ExternalMemory, external_memory_model
from isreplay.worlds.model import FiniteModel, FiniteWorldEnv, deterministic_model
from isreplay.worlds.robot import RobotCollisionEnv

#: Registered world id → one-line description.
WORLDS: dict[str, str] = {
    "isreplay/LeftRight-v0": "left-right world, 8 cells, observes its half; T=100 (thesis §2.7)",
    "isreplay/LeftRightFull-v0": "left-right world observing its cell; T=100 (thesis §3.2.2)",
    "isreplay/LoadUnload-v0": "load-unload, 5 cells, hidden load; optimum 13 deliveries in T=100 (thesis §3.1.4)",
    "isreplay/BlindLoadUnload-v0": "blind load-unload, 3 cells, one observation; optimum 25 in T=100 (thesis fig 3.3)",
    "isreplay/Cooperate-v0": "cooperate world, two reward sources, T=20 (thesis §4.2.3)",
    "isreplay/RobotCollision-v0": "robot collision world, continuous (x, y), goal vs collisions, T=20 (thesis §4.3.2)",
}

#: The registered worlds with a finite model (``finite_model`` and exact evaluation work).
FINITE_WORLDS: tuple[str, ...] = (
    "isreplay/LeftRight-v0",
    "isreplay/LeftRightFull-v0",
    "isreplay/LoadUnload-v0",
    "isreplay/BlindLoadUnload-v0",
    "isreplay/Cooperate-v0",
)

_ENTRY_POINTS: dict[str, str] = {
    "isreplay/LeftRight-v0": "isreplay.worlds.leftright:LeftRightEnv",
    "isreplay/LeftRightFull-v0": "isreplay.worlds.leftright:LeftRightFullEnv",
    "isreplay/LoadUnload-v0": "isreplay.worlds.loadunload:LoadUnloadEnv",
    "isreplay/BlindLoadUnload-v0": "isreplay.worlds.loadunload:BlindLoadUnloadEnv",
    "isreplay/Cooperate-v0": "isreplay.worlds.cooperate:CooperateEnv",
    "isreplay/RobotCollision-v0": "isreplay.worlds.robot:RobotCollisionEnv",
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


def _unknown_id_message(env_id: str) -> str:
    lookup: dict[str, str] = {}
    for known_id in list(gymnasium.envs.registry):
        lookup.setdefault(known_id.lower(), known_id)
        lookup.setdefault(known_id.split("/")[-1].lower(), known_id)
    matches = difflib.get_close_matches(env_id.lower(), list(lookup), n=5, cutoff=0.6)
    close = list(dict.fromkeys(lookup[m] for m in matches))[:3]
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return f"unknown world {env_id!r}{hint} (isreplay worlds: {', '.join(WORLDS)}; or give 'module:callable')"


def _make_from_callable(env_id: str, kwargs: dict[str, Any]) -> gymnasium.Env:
    module_name, _, attr = env_id.rpartition(":")
    if not module_name or not attr:
        raise WorldError(f"world {env_id!r} must be a registered id or 'module:callable'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise WorldError(f"world {env_id!r}: cannot import module {module_name!r} ({e})") from None
    factory = getattr(module, attr, None)
    if factory is None:
        raise WorldError(f"world {env_id!r}: module {module_name!r} has no attribute {attr!r}")
    if not callable(factory):
        raise WorldError(f"world {env_id!r}: {module_name}.{attr} is not callable")
    try:
        env = factory(**kwargs)
    except (TypeError, ValueError) as e:
        raise WorldError(f"world {env_id!r} rejected its arguments {kwargs}: {e}") from None
    except WorldError as e:
        raise WorldError(f"world {env_id!r}: {e}") from None
    if not isinstance(env, gymnasium.Env):
        raise WorldError(f"world {env_id!r}: {module_name}.{attr}() returned {type(env).__name__}, not a gymnasium.Env")
    return env


def make_env(env_id: str, env_kwargs: dict | None = None, external_memory: int | None = None) -> gymnasium.Env:
    """Build a world: a registered Gymnasium id or ``"module:callable"``.

    Args:
        env_id: e.g. ``"isreplay/LoadUnload-v0"`` (any id registered with Gymnasium),
            or ``"mypackage.worlds:make_world"``, a callable returning a ``gymnasium.Env``.
        env_kwargs: keyword arguments for the world's constructor (e.g. ``{"horizon": 50}``).
        external_memory: wrap the world in :class:`ExternalMemory` with this many
            memory states.

    Raises:
        WorldError: unknown id, unusable module or callable, arguments the constructor
            rejects, a return value that is not an environment, or external memory on a
            world without discrete observations and actions.
    """
    if not isinstance(env_id, str) or not env_id:
        raise WorldError(f"a world id must be a non-empty string, got {env_id!r}")
    kwargs = dict(env_kwargs or {})
    if env_id in gymnasium.envs.registry:
        try:
            env = gymnasium.make(env_id, **kwargs)
        except (TypeError, ValueError) as e:
            raise WorldError(f"world {env_id!r} rejected its arguments {kwargs}: {e}") from None
        except WorldError as e:
            raise WorldError(f"world {env_id!r}: {e}") from None
        except gymnasium.error.Error as e:
            raise WorldError(f"world {env_id!r} cannot be made: {e}") from None
    elif ":" in env_id:
        env = _make_from_callable(env_id, kwargs)
    else:
        raise WorldError(_unknown_id_message(env_id))
    if external_memory is not None:
        try:
            env = ExternalMemory(env, external_memory)
        except WorldError as e:
            raise WorldError(f"world {env_id!r}: {e}") from None
    return env


def reward_sources(env: gymnasium.Env) -> tuple[str, ...]:
    """The names of the world's reward sources.

    ``reward_sources`` of the environment (through wrappers) if it declares them;
    otherwise from the shape of its ``reward_space``: ``("reward",)`` for one source,
    ``("reward1", ..., "rewardK")`` for K > 1; a world without ``reward_space`` has one
    scalar source, ``("reward",)``.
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
    try:
        space = env.get_wrapper_attr("reward_space")
    except AttributeError:
        return ("reward",)
    shape = getattr(space, "shape", None) or ()
    k = 1 if len(shape) == 0 else int(shape[0])
    if len(shape) > 1 or k < 1:
        raise WorldError(f"world {env} has reward_space {space}; expected shape (K,)")
    return ("reward",) if k == 1 else tuple(f"reward{i + 1}" for i in range(k))


def finite_model(env: gymnasium.Env) -> FiniteModel:
    """The :class:`FiniteModel` of a world (through wrappers), for exact evaluation."""
    try:
        model_fn = env.get_wrapper_attr("model")
    except AttributeError:
        raise WorldError(f"world {env} has no finite model (exact evaluation needs a `model()` method)") from None
    model = model_fn() if callable(model_fn) else model_fn
    if not isinstance(model, FiniteModel):
        raise WorldError(f"world {env}: model() returned {type(model).__name__}, not a FiniteModel")
    return model


def default_features(env: gymnasium.Env) -> str | None:
    """The name of the world's default Boltzmann feature map (through wrappers), or None."""
    try:
        return env.get_wrapper_attr("default_features")
    except AttributeError:
        return None


register_worlds()

__all__ = [
    "FINITE_WORLDS",
    "WORLDS",
    "BlindLoadUnloadEnv",
    "CooperateEnv",
    "ExternalMemory",
    "FiniteModel",
    "FiniteWorldEnv",
    "LeftRightEnv",
    "LeftRightFullEnv",
    "LoadUnloadEnv",
    "RobotCollisionEnv",
    "cooperate_model",
    "default_features",
    "deterministic_model",
    "external_memory_model",
    "finite_model",
    "leftright_model",
    "loadunload_model",
    "make_env",
    "register_worlds",
    "reward_sources",
]
