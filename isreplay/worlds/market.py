"""The market-maker worlds of thesis chapter 5 (Chan & Shelton 2001): basic and spread models.

The dynamics are a few pure array functions shared by the Gymnasium environments (one
trial, ``n = 1``) and by :func:`market_rollout` (all trials of an evaluation at once),
so the vectorised simulator samples exactly the process the environments do:

* :func:`market_event`: one event per step (``shared/worlds.md``): the true price p*
  moves up or down by 1 (λp each), an uninformed trader buys or sells (λu each), or an
  informed trader arrives (λi) and buys at the ask if p* > ask, sells at the bid if
  p* < bid. Every trade is one share at the quote. In the basic model bid = ask = the
  quote p, so the informed trader buys if p* > p and sells if p* < p.
* :func:`basic_requote`: the basic model's action moves the quote (0 = lower by 1,
  1 = hold, 2 = raise by 1);
* :func:`spread_requote`: the spread model's action (0 = narrow, 1 = keep, 2 = widen
  the spread) combined with the built-in reflex on the imbalance (thesis fig 5.7).

In both, the imbalance (buys − sells since the last quote change) is reset to 0 when
any quote changes. Profit = cash + inventory · p* (the inventory liquidated at the
true price), paid only at the last step.

Timing (the convention of ``shared/worlds.md``, one event per step): ``reset`` starts
the day (p* = 100, quotes at 100, or 99/101 for the spread model) and draws the first
event; the agent sees the order (or the imbalance after it) as x_0, picks a_0, the
quotes move, then the next event is drawn with the new quotes and seen as x_1, and so
on: a day has T = 100 events, each followed by one action (the last action moves the
quotes after the last trade and changes nothing).
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from isreplay.errors import WorldError
from isreplay.worlds.model import check_horizon, check_step

# events of one step
TRUE_UP, TRUE_DOWN, UNINFORMED_BUY, UNINFORMED_SELL, INFORMED = 0, 1, 2, 3, 4
EVENT_NAMES = ("true price up", "true price down", "uninformed buy", "uninformed sell", "informed arrival")
# orders (the trader's side), the raw observation of memory policies
SELL, NO_ORDER, BUY = 0, 1, 2
ORDER_NAMES = ("sell", "none", "buy")
# actions of the basic model; of the spread model (narrow, keep, widen)
LOWER, HOLD, RAISE = 0, 1, 2
NARROW, KEEP, WIDEN = 0, 1, 2

START_PRICE = 100
#: The spread model's opening bid and ask.
START_BID, START_ASK = 99, 101
HORIZON = 100
#: Reactive policies observe the imbalance clipped to [-CLIP, CLIP], as index imbalance + CLIP.
CLIP = 3
#: The spread model observes the spread, any spread above this observed as this.
SPREAD_CLIP = 4
#: The observation of the basic model: the clipped imbalance (reactive policies) or the
#: raw order (memory policies).
OBSERVATIONS = ("imbalance", "orders")


def check_noise(noise: Any) -> float:
    """Validate the ``noise`` keyword argument (λu / λi, the share of uninformed traders)."""
    if isinstance(noise, bool) or not isinstance(noise, (int, float, np.integer, np.floating)) \
            or not np.isfinite(noise) or noise < 0:
        raise WorldError(f"Expect `noise` to be a finite number >= 0, actually: {noise!r}")
    return float(noise)


def event_probabilities(noise: float) -> np.ndarray:
    """``[5]`` probabilities of the events (p* up, p* down, uninformed buy, uninformed sell,
    informed arrival) of one step (thesis §5.2.1):

        2 λp + 2 λu + λi = 1,  λi = 5 λp,  λu = noise · λi,  so λp = 1 / (7 + 10 · noise).
    """
    noise = check_noise(noise)
    lp = 1.0 / (7.0 + 10.0 * noise)
    li = 5.0 * lp
    lu = noise * li
    return np.array([lp, lp, lu, lu, li])


def draw_events(u: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """``[n]`` events from ``[n]`` uniforms in [0, 1) (inverse CDF over :func:`event_probabilities`)."""
    cum = np.cumsum(probs)
    return np.minimum(np.searchsorted(cum, u, side="right"), len(probs) - 1)


def market_event(
    true_price: np.ndarray, bid: np.ndarray, ask: np.ndarray, cash: np.ndarray, inventory: np.ndarray,
    imbalance: np.ndarray, events: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One event for n markets at once (``shared/worlds.md``).

    Returns ``(true_price', cash', inventory', imbalance', order)`` with ``order`` 0 = a
    trader sold, 1 = no order, 2 = a trader bought. A buy is one share at the ask (the
    market-maker's cash rises by the ask, its inventory falls by 1, the imbalance rises
    by 1); a sell is one share at the bid. The informed trader buys if p* > ask, sells
    if p* < bid, and does nothing otherwise.
    """
    up = events == TRUE_UP
    down = events == TRUE_DOWN
    informed = events == INFORMED
    buy = (events == UNINFORMED_BUY) | (informed & (true_price > ask))
    sell = (events == UNINFORMED_SELL) | (informed & (true_price < bid))
    true_price = true_price + up - down
    cash = cash + np.where(buy, ask, 0) - np.where(sell, bid, 0)
    inventory = inventory - buy + sell
    imbalance = imbalance + buy - sell
    order = np.where(buy, BUY, np.where(sell, SELL, NO_ORDER))
    return true_price, cash, inventory, imbalance, order


def basic_requote(
    bid: np.ndarray, ask: np.ndarray, imbalance: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The basic model's quote move: 0 = lower by 1, 1 = hold, 2 = raise by 1 (bid = ask);
    the imbalance is reset to 0 where the quote changes."""
    delta = np.asarray(actions) - 1
    return bid + delta, ask + delta, np.where(delta != 0, 0, imbalance)


#: Thesis fig 5.7: (bid change, ask change) by [action][imbalance sign + 1], for the
#: actions narrow / keep / widen and the imbalance negative / zero / positive.
SPREAD_TABLE = np.array(
    [
        [[0, -1], [1, -1], [1, 0]],  # narrow
        [[-1, -1], [0, 0], [1, 1]],  # keep
        [[-1, 0], [-1, 1], [0, 1]],  # widen
    ],
    dtype=np.int64,
)
SPREAD_TABLE.setflags(write=False)


def spread_requote(
    bid: np.ndarray, ask: np.ndarray, imbalance: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The spread model's quote move (thesis fig 5.7).

    The built-in reflex moves the midquote down for a negative imbalance, up for a
    positive one; the action (0 = narrow, 1 = keep, 2 = widen) combines with it as in
    :data:`SPREAD_TABLE`. A change that would make bid > ask is not applied to the side
    that would cross: where the new bid would exceed the new ask, a bid that was to rise
    keeps its value and an ask that was to fall keeps its value (so narrowing a spread of
    1 at imbalance 0, which moves both sides inward, leaves both; narrowing a spread of 0
    at a negative imbalance, 0/−, leaves the ask). The imbalance is reset to 0 where a
    quote changed.
    """
    change = SPREAD_TABLE[np.asarray(actions), np.sign(imbalance) + 1]  # [n, 2]
    db, da = change[:, 0], change[:, 1]
    cross = bid + db > ask + da
    db = np.where(cross & (db > 0), 0, db)
    da = np.where(cross & (da < 0), 0, da)
    moved = (db != 0) | (da != 0)
    return bid + db, ask + da, np.where(moved, 0, imbalance)


def imbalance_observation(imbalance: np.ndarray) -> np.ndarray:
    """The reactive observation: imbalance clipped to [-3, 3], as index imbalance + 3 (0..6)."""
    return np.clip(imbalance, -CLIP, CLIP) + CLIP


def spread_observation(bid: np.ndarray, ask: np.ndarray) -> np.ndarray:
    """The spread model's observation: the spread, any spread above 4 observed as 4 (0..4)."""
    return np.minimum(ask - bid, SPREAD_CLIP)


def _check_observation(observation: Any) -> str:
    if observation not in OBSERVATIONS:
        raise WorldError(f"Expect `observation` to be one of {', '.join(OBSERVATIONS)}, actually: {observation!r}")
    return str(observation)


def market_rollout(
    choose: Callable[[int, np.ndarray, np.random.Generator], np.ndarray],
    n_trials: int,
    rng: np.random.Generator,
    *,
    noise: float = 0.0,
    horizon: int = HORIZON,
    spread: bool = False,
    observation: str = "imbalance",
    record: dict | None = None,
    event_uniforms: np.ndarray | None = None,
) -> np.ndarray:
    """The returns of n trials simulated together: ``[n, 1]`` (profit) for the basic model,
    ``[n, 2]`` (profit, spread) for the spread model.

    ``choose(t, observations [n], rng)`` returns the ``[n]`` actions of step t. The loop is
    over time steps only; each step is :func:`market_event` then the requote. With a
    dict ``record``, ``record["true_price"]``, ``["bid"]``, ``["ask"]`` get the ``[T, n]``
    prices in force at each step's event, ``["net_worth"]`` the ``[T, n]`` true net
    worth (cash + inventory · p*) after it, and ``["observation"]``, ``["action"]`` the
    ``[T, n]`` observations and actions. Step t's events are drawn from
    ``rng.random(n)``, or from column t of ``event_uniforms`` ``[n, T]`` where given
    (each trial's own stream, as the environment draws it).
    """
    horizon = check_horizon(horizon)
    observation = _check_observation(observation)
    probs = event_probabilities(noise)
    n = int(n_trials)
    p_true = np.full(n, START_PRICE, dtype=np.int64)
    bid = np.full(n, START_BID if spread else START_PRICE, dtype=np.int64)
    ask = np.full(n, START_ASK if spread else START_PRICE, dtype=np.int64)
    cash = np.zeros(n, dtype=np.int64)
    inv = np.zeros(n, dtype=np.int64)
    imb = np.zeros(n, dtype=np.int64)
    spread_sum = np.zeros(n)
    requote = spread_requote if spread else basic_requote
    if record is not None:
        for key in ("true_price", "bid", "ask", "net_worth", "observation", "action"):
            record[key] = np.empty((horizon, n), dtype=np.int64)
    for t in range(horizon):
        if record is not None:
            record["true_price"][t], record["bid"][t], record["ask"][t] = p_true, bid, ask
        spread_sum -= ask - bid
        u = rng.random(n) if event_uniforms is None else event_uniforms[:, t]
        p_true, cash, inv, imb, order = market_event(p_true, bid, ask, cash, inv, imb, draw_events(u, probs))
        if record is not None:
            record["net_worth"][t] = cash + inv * p_true
        if spread:
            obs = spread_observation(bid, ask)
        else:
            obs = imbalance_observation(imb) if observation == "imbalance" else order
        actions = np.asarray(choose(t, obs, rng), dtype=np.int64)
        if actions.shape != (n,) or (n and (actions.min() < 0 or actions.max() > 2)):
            raise WorldError(f"choose() must return {n} actions in 0..2, got shape {list(actions.shape)}")
        if record is not None:
            record["observation"][t], record["action"][t] = obs, actions
        bid, ask, imb = requote(bid, ask, imb, actions)
    profit = (cash + inv * p_true).astype(float)
    return np.stack([profit, spread_sum], axis=1) if spread else profit[:, None]


def controller_chooser(controller: Any, n_trials: int, rng: np.random.Generator) -> Callable:
    """A ``choose(t, observations, rng)`` for :func:`market_rollout` that runs a finite-state
    controller (a reactive policy is one with one memory state) in every trial: it keeps
    the trials' memory states, drawn m_0 ~ μ₀, then a_t ~ π_a(x_t, m_t), m_{t+1} ~ π_m(x_t, m_t)."""
    pa = np.cumsum(np.asarray(controller.action_probs, dtype=float), axis=-1)
    pm = np.cumsum(np.asarray(controller.memory_probs, dtype=float), axis=-1)
    m0 = np.cumsum(np.asarray(controller.initial_memory, dtype=float))
    n_mem = len(m0)

    def draw(cum: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.minimum((cum <= u[:, None]).sum(axis=1), cum.shape[1] - 1)

    memory = np.zeros(n_trials, dtype=np.int64) if n_mem == 1 else draw(np.broadcast_to(m0, (n_trials, n_mem)), rng.random(n_trials))

    def choose(t: int, obs: np.ndarray, g: np.random.Generator) -> np.ndarray:
        nonlocal memory
        if obs.size and obs.max() >= pa.shape[0]:
            raise WorldError(f"the policy is for {pa.shape[0]} observations, the world observed {int(obs.max())}")
        actions = draw(pa[obs, memory], g.random(len(obs)))
        if n_mem > 1:
            memory = draw(pm[obs, memory], g.random(len(obs)))
        return actions

    return choose


class _MarketBase(gymnasium.Env):
    """What both market worlds share: the state, reset, step and the vectorised paths."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi"], "render_fps": 4}
    _spread: ClassVar[bool] = False

    def __init__(self, noise: float, horizon: int, observation: str, render_mode: str | None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise WorldError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.noise = check_noise(noise)
        self._horizon = check_horizon(horizon)
        self.observation = _check_observation(observation)
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(3)
        self._probs = event_probabilities(self.noise)
        self._state: dict[str, np.ndarray] | None = None
        self._t = 0

    @property
    def horizon(self) -> int:
        return self._horizon

    def _start(self) -> tuple[int, int]:
        return (START_BID, START_ASK) if self._spread else (START_PRICE, START_PRICE)

    def _event(self) -> None:
        s = self._state
        events = draw_events(np.array([self.np_random.random()]), self._probs)
        s["true_price"], s["cash"], s["inventory"], s["imbalance"], s["order"] = market_event(
            s["true_price"], s["bid"], s["ask"], s["cash"], s["inventory"], s["imbalance"], events)

    def _observe(self) -> int:
        s = self._state
        if self._spread:
            return int(spread_observation(s["bid"], s["ask"])[0])
        if self.observation == "imbalance":
            return int(imbalance_observation(s["imbalance"])[0])
        return int(s["order"][0])

    def _net_worth(self) -> int:
        s = self._state
        return int(s["cash"][0] + s["inventory"][0] * s["true_price"][0])

    def _info(self) -> dict[str, Any]:
        s = self._state
        info = {
            "t": self._t,
            "true_price": int(s["true_price"][0]),
            "bid": int(s["bid"][0]),
            "ask": int(s["ask"][0]),
            "cash": int(s["cash"][0]),
            "inventory": int(s["inventory"][0]),
            "imbalance": int(s["imbalance"][0]),
            "order": int(s["order"][0]),
            "net_worth": self._net_worth(),
        }
        if not self._spread:
            info["quote"] = info["bid"]
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        bid, ask = self._start()
        one = lambda v: np.array([v], dtype=np.int64)  # noqa: E731
        self._state = {"true_price": one(START_PRICE), "bid": one(bid), "ask": one(ask), "cash": one(0),
                       "inventory": one(0), "imbalance": one(0), "order": one(NO_ORDER)}
        self._t = 0
        self._spread_faced = float(ask - bid)
        self._event()
        return self._observe(), self._info()

    def step(self, action):
        check_step(self, self._state is not None, self._t, self._horizon, 3, action)
        s = self._state
        requote = spread_requote if self._spread else basic_requote
        s["bid"], s["ask"], s["imbalance"] = requote(s["bid"], s["ask"], s["imbalance"], np.array([int(action)]))
        faced = self._spread_faced
        self._t += 1
        last = self._t >= self._horizon
        profit = float(self._net_worth()) if last else 0.0
        if not last:
            self._spread_faced = float(s["ask"][0] - s["bid"][0])
            self._event()
        reward = np.array([profit, -faced]) if self._spread else np.array([profit])
        return self._observe(), reward, False, last, self._info()

    def batch_returns(
        self, choose: Callable[[int, np.ndarray, np.random.Generator], np.ndarray], n_trials: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """``[n_trials, K]`` returns of this world simulated for all trials at once (:func:`market_rollout`)."""
        return market_rollout(choose, n_trials, rng, noise=self.noise, horizon=self._horizon, spread=self._spread,
                              observation=self.observation)

    def controller_returns(self, controller: Any, n_trials: int, rng: np.random.Generator) -> np.ndarray:
        """``[n_trials, K]`` returns of a finite-state controller (or a reactive table as one)
        run in all trials at once (:func:`controller_chooser`, :func:`market_rollout`)."""
        return self.batch_returns(controller_chooser(controller, n_trials, rng), n_trials, rng)

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self._state is None:
            return "t=0 (not reset)\n"
        i = self._info()
        return (f"t={self._t}/{self._horizon} true={i['true_price']} bid={i['bid']} ask={i['ask']} "
                f"inventory={i['inventory']} cash={i['cash']} imbalance={i['imbalance']}\n")


class MarketEnv(_MarketBase):
    """The basic market-maker: one quote against informed and uninformed traders.

    ## Description
    One security with a hidden true price p* and the market-maker's quote p, both 100 at
    the open (thesis §5.2; Chan & Shelton 2001). Each of the T = 100 steps of a trading
    day has exactly one event: p* moves up or down by 1 (probability λp each), an
    uninformed trader buys or sells one share at p (λu each), or an informed trader
    arrives (λi) and buys if p* > p, sells if p* < p, does nothing if they are equal;
    λp = 1 / (7 + 10 · noise), λi = 5 λp, λu = noise · λi. The market-maker then sees
    the order and moves its quote, which applies from the next step. It loses to the
    informed traders and breaks even with the uninformed ones; cash and inventory may go
    negative.

    ## Action Space
    ``Discrete(3)``: 0 = lower the quote by 1, 1 = hold, 2 = raise by 1.

    ## Observation Space
    With ``observation="imbalance"`` (default, for reactive policies): ``Discrete(7)``,
    the imbalance (buys − sells since the quote last changed) clipped to [-3, 3], as
    index imbalance + 3. With ``observation="orders"`` (for memory policies):
    ``Discrete(3)``, the order of this step: 0 = sell, 1 = none, 2 = buy.

    ## Reward
    One source, ``profit``: 0 until the last step, then cash + inventory · p* (the
    inventory liquidated at the true price). Expected profit is exact through
    :meth:`exact_returns` (a Markov chain over (p − p*, imbalance),
    :mod:`isreplay.worlds.market_exact`) for any policy with a controller form.

    ## Starting State
    p* = p = 100, no cash, no inventory, imbalance 0; the first event is drawn at reset.

    ## Episode End
    Truncates after ``horizon`` (default 100) actions; never terminates.

    ## Information
    ``info`` holds the hidden state after the step's event: ``true_price``, ``quote``
    (= ``bid`` = ``ask``), ``cash``, ``inventory``, ``imbalance``, ``order`` and
    ``net_worth`` = cash + inventory · p* (the true net worth; its change is the per-step
    reward SARSA needed, :func:`isreplay.baselines.sarsa`), and ``t``.

    ## Arguments
    ``noise`` (default 0.2): λu / λi; ``observation``: ``"imbalance"`` or ``"orders"``;
    ``horizon`` (default 100).

    ## References
    Shelton (2001), §5.2; N. T. Chan and C. R. Shelton (2001), "An electronic
    market-maker", MIT AI Memo 2001-005.
    """

    def __init__(self, noise: float = 0.2, observation: str = "imbalance", horizon: int = HORIZON,
                 render_mode: str | None = None):
        super().__init__(noise, horizon, observation, render_mode)
        self.observation_space = spaces.Discrete(2 * CLIP + 1 if self.observation == "imbalance" else 3)
        bound = float(self._horizon * (self._horizon + 1))  # |profit| <= sum over steps of 2t
        self.reward_space = spaces.Box(np.array([-bound]), np.array([bound]), shape=(1,), dtype=np.float64)
        self.reward_sources: tuple[str, ...] = ("profit",)
        #: Boltzmann policies on the imbalance default to the four features of §5.2.3.
        self.default_features = "market" if self.observation == "imbalance" else None

    def exact_evaluation(self, policy: Any) -> Any:
        """The :class:`~isreplay.worlds.market_exact.MarketExact` of ``policy``: expected
        profit, its standard deviation, and the truncation error bound."""
        from isreplay.worlds.market_exact import market_exact

        return market_exact(policy, self.noise, self._horizon, observation=self.observation)

    def exact_returns(self, policy: Any) -> np.ndarray:
        """``[1]`` exact expected profit of ``policy`` (:func:`~isreplay.worlds.market_exact.market_exact`)."""
        return self.exact_evaluation(policy).returns


class MarketSpreadEnv(_MarketBase):
    """The spread market-maker: bid and ask quotes, a built-in reflex, two objectives.

    ## Description
    The basic model (:class:`MarketEnv`) with a bid and an ask, 99 and 101 at the open
    (thesis §5.3). Informed traders buy at the ask if p* > ask and sell at the bid if
    p* < bid; uninformed traders buy at the ask or sell at the bid. The midquote follows
    a built-in reflex learned in the basic model: down after a negative imbalance, up
    after a positive one; the agent only decides whether to narrow, keep or widen the
    spread, and the reflex and the action together move the quotes as in thesis fig 5.7
    (:data:`SPREAD_TABLE`, :func:`spread_requote`).

    ## Action Space
    ``Discrete(3)``: 0 = narrow, 1 = keep, 2 = widen the spread.

    ## Observation Space
    ``Discrete(5)``: the spread ask − bid, any spread above 4 observed as 4.

    ## Reward
    A float64 array of shape ``(2,)``, sources (``profit``, ``spread``): ``profit`` as in
    the basic model, paid at the last step; ``spread`` is −(ask − bid) of the quotes the
    step's event faced, every step (its return is minus the sum of the day's spreads).

    ## Starting State
    p* = 100, bid 99, ask 101; the first event is drawn at reset.

    ## Episode End
    Truncates after ``horizon`` (default 100) actions; never terminates.

    ## Information
    As the basic model: ``true_price``, ``bid``, ``ask``, ``cash``, ``inventory``,
    ``imbalance``, ``order``, ``net_worth``, ``t``.

    ## Arguments
    ``noise`` (default 0.2); ``horizon`` (default 100).

    ## References
    Shelton (2001), §5.3 and figs 5.7, 5.8; Chan and Shelton (2001).
    """

    _spread: ClassVar[bool] = True

    def __init__(self, noise: float = 0.2, horizon: int = HORIZON, render_mode: str | None = None):
        super().__init__(noise, horizon, "imbalance", render_mode)
        self.observation_space = spaces.Discrete(SPREAD_CLIP + 1)
        bound = float(self._horizon * (self._horizon + 1))
        worst = float(self._horizon * (START_ASK - START_BID + 2 * self._horizon))
        self.reward_space = spaces.Box(np.array([-bound, -worst]), np.array([bound, 0.0]), shape=(2,), dtype=np.float64)
        self.reward_sources: tuple[str, ...] = ("profit", "spread")
        self.default_features = None


# ----------------------------------------------------------------------------- policies
def threshold_policy(k: int) -> Any:
    """Threshold policy k on the clipped imbalance (``shared/worlds.md``): raise when
    imbalance ≥ k, lower when ≤ −k, else hold; a deterministic 7 × 3 table, k in 1..3."""
    from isreplay.policies import TabularPolicy

    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= CLIP:
        raise WorldError(f"Expect a threshold k in 1..{CLIP} (the observation is clipped at {CLIP}), actually: {k!r}")
    imb = np.arange(-CLIP, CLIP + 1)
    action = np.where(imb >= k, RAISE, np.where(imb <= -k, LOWER, HOLD))
    return TabularPolicy(np.eye(3)[action])


def hold_policy(n_observations: int = 2 * CLIP + 1) -> Any:
    """The policy that never changes its quote (the dashed line of thesis fig 5.2)."""
    from isreplay.policies import TabularPolicy

    return TabularPolicy(np.tile(np.eye(3)[HOLD], (n_observations, 1)))


def episode_trace(env: gymnasium.Env, policy: Any, seed: int | None = None,
                  rng: np.random.Generator | None = None) -> dict[str, Any]:
    """One day of ``policy`` in a market world, for :func:`isreplay.plots.plot_price_trace`
    (thesis fig 5.4): ``[T]`` arrays of the hidden ``true_price`` after each step's event,
    the ``bid`` and ``ask`` that event faced (the quote, in the basic model) and the
    ``net_worth`` after it, and the day's ``profit``."""
    from isreplay.simulate import world_seed  # the world's stream, apart from the policy's

    rng = np.random.default_rng(seed) if rng is None else rng
    obs, info = env.reset(seed=None if seed is None else world_seed(seed))
    rows = [info]
    state = policy.initial_state(rng)
    profit = 0.0
    while True:
        action, state = policy.act(state, obs, rng)
        obs, reward, terminated, truncated, info = env.step(action)
        profit += float(np.asarray(reward, dtype=float).reshape(-1)[0])
        if terminated or truncated:
            break
        rows.append(info)
    out: dict[str, Any] = {k: np.array([r[k] for r in rows]) for k in ("true_price", "bid", "ask", "net_worth")}
    out["profit"] = profit
    return out


__all__ = [
    "CLIP",
    "EVENT_NAMES",
    "MarketEnv",
    "MarketSpreadEnv",
    "SPREAD_TABLE",
    "basic_requote",
    "controller_chooser",
    "episode_trace",
    "event_probabilities",
    "hold_policy",
    "market_event",
    "market_rollout",
    "spread_requote",
    "threshold_policy",
]
