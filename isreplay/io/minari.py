"""Minari datasets (Farama Foundation's format for offline RL data), read and written.

A Minari episode holds T + 1 observations (the last one after the final action), T
actions and rewards, and ``infos`` arrays of T + 1 entries (the first is the reset's).
An episode becomes a trial of its first T observations. Behaviour probabilities come
from ``--behaviour-policy`` or from an ``infos`` key (``--propensity-info KEY``: T + 1
entries, the probability of action t at entry t + 1, or T entries, at entry t).

An export (:func:`export_minari`) writes the hdf5 format (the arrow format of Minari
0.5 does not read back a scalar ``Discrete`` observation), with the world's env spec
where the store has a world, each step's behaviour probability in ``infos["action_prob"]``
(NaN where the policy is not reactive), the behaviour policy's index in
``infos["isreplay_policy"]``, and the store's description and specs as the dataset's
``isreplay`` metadata. isreplay keeps no final observation, so the export repeats the
last one. Needs ``pip install 'isreplay[minari]'``.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

from isreplay.errors import IsReplayError, StoreError
from isreplay.io.log import StepLog
from isreplay.store import StoreInfo, parse_json_text

INSTALL_HINT = "reading and writing Minari datasets needs the minari extra: pip install 'isreplay[minari]'"
META_KEY = "isreplay"
POLICY_INFO_KEY = "isreplay_policy"
PROB_INFO_KEY = "action_prob"


def _minari():
    try:
        import minari
    except ImportError:
        raise IsReplayError(INSTALL_HINT) from None
    return minari


def _is_path(text: str) -> bool:
    return text.startswith(("/", "./", "../", "~")) or Path(text).exists()


def open_dataset(dataset: str):
    """A Minari dataset by local path (its directory or its ``data`` directory) or by id."""
    minari = _minari()
    from minari.dataset.minari_dataset import MinariDataset

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if _is_path(dataset):
                p = Path(dataset).expanduser()
                if (p / "data").is_dir():
                    p = p / "data"
                if not p.is_dir():
                    raise StoreError(f"minari:{dataset}: no such dataset directory")
                return MinariDataset(str(p))
            return minari.load_dataset(dataset)
    except IsReplayError:
        raise
    except Exception as e:  # minari raises FileNotFoundError, ValueError, KeyError...
        msg = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StoreError(f"minari:{dataset}: cannot open the dataset ({msg})") from None


def read_minari(dataset: str, propensity_info: str | None = None) -> StepLog:
    """A Minari dataset's episodes as a :class:`StepLog` (problems recorded, not raised)."""
    ds = open_dataset(dataset)
    meta_text = ds.storage.metadata.get(META_KEY)
    meta = parse_json_text(meta_text, f"minari:{dataset}: metadata '{META_KEY}'") if isinstance(meta_text, str) else None
    obs_parts, act_parts, rew_parts, lp_parts, prob_parts, ids, pids, lengths = [], [], [], [], [], [], [], []
    policy_names = [p[0] for p in meta["policies"]] if meta else None
    for ep in ds.iterate_episodes():
        T = len(ep.actions) if not isinstance(ep.actions, dict) else 0
        if isinstance(ep.observations, (dict, tuple)) or isinstance(ep.actions, (dict, tuple)):
            raise StoreError(f"minari:{dataset}: episode {ep.id}: dict or tuple spaces are not supported")
        obs = np.asarray(ep.observations, dtype=np.float64)
        obs = obs[:T] if len(obs) == T + 1 else obs
        if len(obs) != T:
            raise StoreError(f"minari:{dataset}: episode {ep.id}: {len(obs)} observations for {T} actions")
        obs_parts.append(obs.reshape(T, -1) if obs.ndim > 1 else obs)
        act_parts.append(np.asarray(ep.actions, dtype=np.float64).reshape(T))
        rew_parts.append(np.asarray(ep.rewards, dtype=np.float64).reshape(T, -1))
        ids.append(str(ep.id))
        lengths.append(T)
        infos = ep.infos or {}
        if propensity_info is not None or (meta and PROB_INFO_KEY in infos):
            key = propensity_info or PROB_INFO_KEY
            if key not in infos:
                raise StoreError(f"minari:{dataset}: episode {ep.id}: infos has no key {key!r} (keys: {sorted(infos)})")
            p = np.asarray(infos[key], dtype=np.float64).reshape(-1)
            p = p[1:] if len(p) == T + 1 else p
            if len(p) != T:
                raise StoreError(f"minari:{dataset}: episode {ep.id}: infos[{key!r}] has {len(p)} entries for {T} steps")
            prob_parts.append(p)
        if policy_names is not None and POLICY_INFO_KEY in infos:
            j = int(np.asarray(infos[POLICY_INFO_KEY]).reshape(-1)[0])
            pids.append(policy_names[j])
    k = {r.shape[1] for r in rew_parts}
    if len(k) > 1:
        raise StoreError(f"minari:{dataset}: episodes have rewards of different sizes {sorted(k)}")
    n_src = k.pop() if k else 1
    obs = np.concatenate(obs_parts) if obs_parts else np.zeros(0)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    log = StepLog(
        source=f"minari:{dataset}", episodes=np.asarray(ids, dtype=object), offsets=offsets, observations=obs,
        actions=np.concatenate(act_parts) if act_parts else np.zeros(0),
        rewards=np.concatenate(rew_parts) if rew_parts else np.zeros((0, n_src)),
        sources=("reward",) if n_src == 1 else tuple(f"reward{i}" for i in range(n_src)),
        columns={"obs": "observations", "action": "actions", "prob": f"infos[{propensity_info or PROB_INFO_KEY!r}]",
                 **{f"reward:{i}": "rewards" for i in range(n_src)}},
    )
    import gymnasium.spaces as gs

    log.observation_discrete = isinstance(ds.observation_space, gs.Discrete)
    if prob_parts:
        v = np.concatenate(prob_parts)
        with np.errstate(divide="ignore", invalid="ignore"):
            log.logp = np.where(v > 0, np.log(np.where(v > 0, v, 1.0)), np.where(np.isnan(v), np.nan, -np.inf))
        log.prob_values = v
    if pids and len(pids) == len(ids):
        log.behaviour_ids = np.asarray(pids, dtype=object)
    spec = ds.spec.env_spec
    if spec is not None:
        log.world_id, log.world_kwargs = spec.id, dict(spec.kwargs or {})
    if meta:
        from isreplay.policies import policy_from_spec

        info = StoreInfo.from_json(meta["store"], f"minari:{dataset}: metadata '{META_KEY}'")
        log.info, log.sources = info, tuple(info.sources)
        for pid, text in meta["policies"]:
            if text is not None:
                log.specs[pid] = policy_from_spec(json.loads(text), default_features=info.default_features)
    return log


@contextlib.contextmanager
def _datasets_root(root: str | None):
    """``MINARI_DATASETS_PATH`` set to ``root`` for the block (a dataset written to a path)."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = root
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _gym_space(space):
    import gymnasium.spaces as gs

    if space.discrete:
        return gs.Discrete(space.n)
    return gs.Box(np.array(space.low), np.array(space.high), shape=tuple(space.shape), dtype=np.float64)


def export_minari(store: str | Path, out: str) -> dict:
    """Write a store as a Minari dataset (hdf5), by id (under ``MINARI_DATASETS_PATH``)
    or at a local path whose last part is a dataset id such as ``leftright-v0``."""
    minari = _minari()
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id

    from isreplay.io.steps import store_steps
    from isreplay.store import Store

    s = Store.open(store)
    df, meta = store_steps(store)
    root, dataset_id = None, out
    if _is_path(out):
        p = Path(out).expanduser().resolve()
        root, dataset_id = str(p.parent), p.name
        if p.exists():
            raise StoreError(f"--out {out}: already exists")
    try:
        parse_dataset_id(dataset_id)
    except ValueError:
        raise StoreError(f"--out {out}: {dataset_id!r} is not a Minari dataset id (such as leftright-v0 or "
                         "namespace/leftright-v0)") from None
    policy_ids = sorted(meta["policies"])
    index = {pid: j for j, pid in enumerate(policy_ids)}
    eps = df.get_column("eps_id").to_numpy()
    starts = np.flatnonzero(np.concatenate([[True], eps[1:] != eps[:-1]])) if len(eps) else np.zeros(0, int)
    offsets = np.concatenate([starts, [len(eps)]])
    info = s.info
    if info.observation_space.discrete:
        obs = df.get_column("obs").to_numpy().astype(np.int64)
    else:
        obs = np.stack([df.get_column(f"obs_{j}").to_numpy() for j in range(info.observation_space.dim)], axis=1)
    acts = df.get_column("actions").to_numpy().astype(np.int64)
    cols = ["rewards"] if len(info.sources) == 1 else [f"rewards_{x}" for x in info.sources]
    rew = np.stack([df.get_column(c).to_numpy() for c in cols], axis=1)
    prob = df.get_column("action_prob").fill_null(np.nan).to_numpy().astype(np.float64)
    pids = df.get_column("policy_id").to_numpy()
    buffers = []
    for i in range(len(starts)):
        a, b = int(offsets[i]), int(offsets[i + 1])
        T = b - a
        o = np.concatenate([obs[a:b], obs[b - 1:b]])
        r = rew[a:b, 0] if rew.shape[1] == 1 else rew[a:b]
        buffers.append(EpisodeBuffer(
            id=i, observations=o, actions=acts[a:b], rewards=r,
            terminations=np.zeros(T, dtype=bool), truncations=np.arange(T) == T - 1,
            infos={PROB_INFO_KEY: np.concatenate([[1.0], prob[a:b]]),
                   POLICY_INFO_KEY: np.full(T + 1, index[pids[a]], dtype=np.int64)},
        ))
    env = None
    if info.world_id:
        from isreplay.worlds import make_env

        try:
            env = make_env(info.world_id, info.world_kwargs, external_memory=info.external_memory)
        except IsReplayError:
            env = None
    spaces = {} if env is not None else {
        "observation_space": _gym_space(info.observation_space), "action_space": _gym_space(info.action_space)}
    text = json.dumps({"store": info.to_json(), "policies": [[pid, meta["policies"][pid]] for pid in policy_ids]},
                      sort_keys=True)
    try:
        with _datasets_root(root), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = minari.create_dataset_from_buffers(
                dataset_id=dataset_id, buffer=buffers, env=env, data_format="hdf5", algorithm_name="isreplay export",
                author="isreplay", author_email="-", code_permalink="-", description=f"exported from {store}", **spaces,
            )
            ds.storage.update_metadata({META_KEY: text})
            path = str(Path(ds.storage.data_path).parent)
    except IsReplayError:
        raise
    except Exception as e:
        msg = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StoreError(f"--out {out}: cannot write the Minari dataset ({msg})") from None
    return {"store": str(store), "out": out, "path": path, "format": "minari", "n_trials": len(buffers),
            "n_steps": int(len(eps)), "sources": list(info.sources)}
