"""External memory: memory states made part of the world (thesis §3.1.4).

Reactive learners (REINFORCE) get memory by acting on a world whose state includes a
memory register they can read and write. Internal memory (finite-state controllers,
thesis §3.1) is what importance sampling uses instead; external memory is the
baseline it must beat.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from isreplay.errors import WorldError
from isreplay.worlds.model import FiniteModel, check_action


def _check_k(k: Any) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise WorldError(f"Expect the number of external memory states to be a positive integer, actually: {k!r}")
    return int(k)


def external_memory_model(model: FiniteModel, k: int) -> FiniteModel:
    """The product model of ``model`` with a k-state memory register.

    State ``s * k + m`` is (world state s, memory m); observation ``x * k + m``; action
    ``a * k + w`` moves the world with a and writes w to the memory:

        P'[(s, m), (a, w), (s', m')] = P[s, a, s'] · [m' = w],
        O'[(s, m), (x, m')] = O[s, x] · [m' = m],
        R'[(s, m), (a, w), (s', m')] = R[s, a, s'],

    and the memory starts at 0.
    """
    k = _check_k(k)
    S, A, X, K = model.n_states, model.n_actions, model.n_observations, model.n_sources
    eye = np.eye(k)
    # [s, m, a, w, s', m'] = P[s, a, s'] * δ(w, m')
    transitions = np.einsum("sat,wn->sawtn", model.transitions, eye)[:, None]
    transitions = np.broadcast_to(transitions, (S, k, A, k, S, k)).reshape(S * k, A * k, S * k)
    # [s, m, x, m'] = O[s, x] * δ(m, m')
    observations = np.einsum("sx,mn->smxn", model.observations, eye).reshape(S * k, X * k)
    rewards = np.broadcast_to(
        model.rewards[:, None, :, None, :, None, :], (S, k, A, k, S, k, K)
    ).reshape(S * k, A * k, S * k, K)
    initial = np.einsum("s,m->sm", model.initial, eye[0]).reshape(S * k)
    names = None
    if model.state_names is not None:
        names = tuple(f"{n}|m{m}" for n in model.state_names for m in range(k))
    return FiniteModel(initial, transitions, observations, rewards, model.horizon, model.sources, names)


class ExternalMemory(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Give a world with discrete observations and actions a k-state memory register.

    ## Description
    The memory m is part of the world (thesis §3.1.4, ``shared/worlds.md``). It starts
    at 0; each action writes the next memory, which is part of the next observation.

    ## Encoding
    With ``X`` observations, ``A`` actions and ``k`` memory states:

    * observation ``x * k + m`` (``Discrete(X * k)``): the world's observation x and
      the current memory m;
    * action ``code = a * k + w`` (``Discrete(A * k)``): the world moves with action
      ``a = code // k`` and the memory becomes ``w = code % k``.

    So with k = 2 on load-unload, observation 7 is (cell 3, memory 1) and action 3 is
    (right, write 1). ``info["memory"]`` carries the memory after each call.

    ## Model
    :meth:`model` returns the product model over (state, memory) (see
    :func:`external_memory_model`), so exact evaluation works on the wrapped world.
    Reward, :attr:`reward_space` and :attr:`reward_sources` are the world's.

    ## References
    Shelton (2001), §3.1.4 and fig 3.4 (external versus internal memory).
    """

    #: Feature maps of the world do not apply to the encoded observations.
    default_features: ClassVar[str | None] = None

    def __init__(self, env: gymnasium.Env, k: int):
        k = _check_k(k)
        if not isinstance(env, gymnasium.Env):
            raise WorldError(f"ExternalMemory wraps a gymnasium.Env, got {type(env).__name__}")
        for name in ("observation_space", "action_space"):
            space = getattr(env, name, None)
            if not isinstance(space, spaces.Discrete):
                raise WorldError(f"external memory needs a Discrete {name.split('_')[0]} space, the world has {space}")
        gymnasium.utils.RecordConstructorArgs.__init__(self, k=k)
        gymnasium.Wrapper.__init__(self, env)
        self.n_memory = k
        self._obs_start = int(env.observation_space.start)
        self._act_start = int(env.action_space.start)
        self.observation_space = spaces.Discrete(int(env.observation_space.n) * k)
        self.action_space = spaces.Discrete(int(env.action_space.n) * k)
        self._memory = 0

    # ------------------------------------------------------------------ encoding
    def encode_observation(self, observation: int, memory: int) -> int:
        return (int(observation) - self._obs_start) * self.n_memory + int(memory)

    def decode_action(self, code: int) -> tuple[int, int]:
        """``(world action, memory write)`` of an encoded action."""
        a, w = divmod(int(code), self.n_memory)
        return a + self._act_start, w

    # ------------------------------------------------------------------ gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._memory = 0
        return self.encode_observation(obs, 0), {**info, "memory": 0}

    def step(self, action):
        check_action(self.action_space, self.action_space.n, action)
        a, w = self.decode_action(action)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self._memory = w
        return self.encode_observation(obs, w), reward, terminated, truncated, {**info, "memory": w}

    # ------------------------------------------------------------------ isreplay extras
    def model(self) -> FiniteModel:
        """The product model over (state, memory), for exact evaluation."""
        try:
            base = self.env.get_wrapper_attr("model")
        except AttributeError:
            raise WorldError(f"world {self.env} has no finite model, so neither has its external-memory form") from None
        return external_memory_model(base(), self.n_memory)

    @property
    def reward_sources(self) -> tuple[str, ...]:
        from isreplay.worlds import reward_sources

        return reward_sources(self.env)

    @property
    def reward_space(self) -> spaces.Space:
        return self.env.get_wrapper_attr("reward_space")
