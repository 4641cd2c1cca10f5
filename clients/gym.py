"""Gymnasium adapter: run any env with a discrete action space through an instance.

::

    import gymnasium as gym
    from clients import AdminClient, AgentClient, Planner
    from clients.gym import GymAdapter, run

    env = gym.make("FrozenLake-v1", is_slippery=True)
    adapter = GymAdapter(env)                       # encoder + action map from the spaces
    with AdminClient() as admin:
        admin.create("lake", **adapter.dimensions())  # n_features, n_actions, n_rewards=1
    with AgentClient("lake") as agent:
        returns = run(env, agent, Planner(seed=1), 10_000, adapter=adapter)
    returns, returns.lengths                        # per finished episode

**Observations -> features in [0, 1]** (:func:`encoder_for`):

- ``Discrete(n, start)``: one-hot over the n values (feature ``x - start`` is 1).
- ``MultiDiscrete(nvec)``: one one-hot block per entry, concatenated (``sum(nvec)``
  features, ``len(nvec)`` of them 1).
- ``Box(low, high)``: each entry (flattened, C order) over ``[low, high]`` by ``bins``
  features. ``mode="bins"``: the bin holding the value is 1 (``high`` itself falls in
  the last bin). ``mode="fuzzy"``: triangular memberships centred on ``bins`` evenly
  spaced points from ``low`` to ``high``; a value between two centres is shared by
  those two in proportion to its distance (they sum to 1), so nearby values share
  features and the model generalises between them. Infinite bounds (CartPole's
  velocities) must be given (``low=``, ``high=``: a number or one per entry).
- ``Tuple`` / ``Dict`` of the above: the parts' features concatenated (Dict in key order).

A value outside its space (a Discrete value out of range, a Box value below ``low`` or
above ``high``, NaN, a wrong shape) raises :class:`ObservationError` (a ``ValueError``)
naming the entry, the value and the range, unless the encoder was built with
``clip=True`` (Box only: values are clipped to ``[low, high]`` first).

**Actions**: ``Discrete(n)`` is N = n binary actions (env action ``start + j`` is the
one-hot vector with ``a_j = 1``); ``MultiDiscrete(nvec)`` is the product of its entries,
N = ``prod(nvec)`` one-hot actions (index ``j`` is the C-order flat index of the
combination), because the model predicts the outcome of each action column alone, not
of combinations. At most :data:`MAX_ACTIONS` combinations. An all-zero vector ("do
nothing") maps to ``noop`` if the :class:`ActionMap` has one, else is refused
(:class:`ActionError`): use a planner that always takes an action
(:class:`~clients.planner.Planner` does by default).

**Episodes**: when the env says ``terminated`` or ``truncated`` the final observation is
sent with the last reward and ``end=True`` (SPEC section 3: the instance resets its
traces, so nothing is learned from one episode's last observation to the next's first).
With a client that has no ``end`` keyword yet the final observation is sent plain.

**Cost per env step** over the wire: one observation put, one ``predict`` query
(``outcomes=False`` unless the planner asks for them) and one completion put.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "ActionError",
    "ActionMap",
    "BoxEncoder",
    "ConcatEncoder",
    "DiscreteEncoder",
    "Encoder",
    "GymAdapter",
    "MAX_ACTIONS",
    "MultiDiscreteEncoder",
    "ObservationError",
    "Returns",
    "encoder_for",
    "observe",
    "run",
]

#: The largest action space (number of one-hot actions) an :class:`ActionMap` accepts.
MAX_ACTIONS = 4096


class ObservationError(ValueError):
    """An observation does not belong to the space its encoder was built for."""


class ActionError(ValueError):
    """An action vector or env action that the action map cannot translate."""


def _spaces() -> Any:
    try:
        from gymnasium import spaces
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("clients.gym needs gymnasium: pip install 'fnc-service[gym]'") from exc
    return spaces


class Encoder:
    """Maps one observation to ``n_features`` values in [0, 1]."""

    n_features: int

    def encode(self, obs: Any) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def __call__(self, obs: Any) -> np.ndarray:
        return self.encode(obs)


def _whole(value: Any, what: str) -> int:
    arr = np.asarray(value)
    if arr.shape != () or not (
        np.issubdtype(arr.dtype, np.integer)
        or (np.issubdtype(arr.dtype, np.floating) and np.isfinite(arr) and arr == np.round(arr))
    ):
        raise ObservationError(f"{what}: expected an integer, got {value!r}")
    return int(arr)


class DiscreteEncoder(Encoder):
    """``Discrete(n, start)``: one-hot, feature ``x - start``."""

    def __init__(self, n: int, start: int = 0, *, name: str = "observation") -> None:
        if int(n) < 1:
            raise ValueError(f"{name}: Discrete space needs n >= 1, got {n}")
        self.n, self.start, self.name = int(n), int(start), name
        self.n_features = self.n

    def encode(self, obs: Any) -> np.ndarray:
        x = _whole(obs, self.name)
        if not self.start <= x < self.start + self.n:
            raise ObservationError(
                f"{self.name}: {x} is outside Discrete({self.n}, start={self.start}), "
                f"i.e. [{self.start}, {self.start + self.n - 1}]"
            )
        out = np.zeros(self.n)
        out[x - self.start] = 1.0
        return out


class MultiDiscreteEncoder(Encoder):
    """``MultiDiscrete(nvec, start)``: one one-hot block per entry, concatenated."""

    def __init__(
        self, nvec: Sequence[int], start: Sequence[int] | None = None, *, name: str = "observation"
    ) -> None:
        self.nvec = np.asarray(nvec, dtype=np.int64).ravel()
        self.start = (
            np.zeros_like(self.nvec) if start is None else np.asarray(start, dtype=np.int64).ravel()
        )
        if (self.nvec < 1).any() or self.start.shape != self.nvec.shape:
            raise ValueError(f"{name}: MultiDiscrete needs every n >= 1, got {self.nvec}")
        self.name = name
        self.offsets = np.concatenate([[0], np.cumsum(self.nvec)[:-1]])
        self.n_features = int(self.nvec.sum())

    def encode(self, obs: Any) -> np.ndarray:
        x = np.asarray(obs)
        if x.size != self.nvec.size or not np.issubdtype(x.dtype, np.number):
            raise ObservationError(f"{self.name}: expected {self.nvec.size} integers, got {obs!r}")
        x = x.ravel()
        if np.issubdtype(x.dtype, np.floating) and not (
            np.isfinite(x).all() and (x == np.round(x)).all()
        ):
            raise ObservationError(f"{self.name}: expected integers, got {obs!r}")
        x = x.astype(np.int64) - self.start
        bad = np.flatnonzero((x < 0) | (x >= self.nvec))
        if bad.size:
            i = int(bad[0])
            raise ObservationError(
                f"{self.name}[{i}]: {int(x[i] + self.start[i])} is outside "
                f"[{int(self.start[i])}, {int(self.start[i] + self.nvec[i] - 1)}]"
            )
        out = np.zeros(self.n_features)
        out[self.offsets + x] = 1.0
        return out


class BoxEncoder(Encoder):
    """``Box``: ``bins`` features per entry, crisp bins or fuzzy triangles (module doc)."""

    def __init__(
        self,
        low: Any,
        high: Any,
        *,
        shape: Sequence[int] | None = None,
        bins: int = 8,
        mode: str = "bins",
        clip: bool = False,
        name: str = "observation",
    ) -> None:
        if mode not in ("bins", "fuzzy"):
            raise ValueError(f"mode: expected 'bins' or 'fuzzy', got {mode!r}")
        if isinstance(bins, bool) or int(bins) != bins or bins < (2 if mode == "fuzzy" else 1):
            raise ValueError(
                f"bins: expected an integer >= {2 if mode == 'fuzzy' else 1}, got {bins!r}"
            )
        shape = tuple(np.shape(low)) if shape is None else tuple(shape)
        self.shape = shape
        size = int(np.prod(shape)) if shape else 1
        self.low = np.broadcast_to(np.asarray(low, dtype=np.float64), shape).ravel().copy()
        self.high = np.broadcast_to(np.asarray(high, dtype=np.float64), shape).ravel().copy()
        for i in range(size):
            lo, hi = self.low[i], self.high[i]
            if not (np.isfinite(lo) and np.isfinite(hi)) or abs(lo) > 1e30 or abs(hi) > 1e30:
                raise ValueError(
                    f"{name}[{i}]: the Box bound [{lo:g}, {hi:g}] is not finite: give the range "
                    "to encode with low= and high= (a number or one per entry)"
                )
            if not hi > lo:
                raise ValueError(f"{name}[{i}]: expected low < high, got [{lo:g}, {hi:g}]")
        self.bins, self.mode, self.clip, self.name = int(bins), mode, bool(clip), name
        self.size = size
        self.n_features = size * self.bins

    def encode(self, obs: Any) -> np.ndarray:
        try:
            x = np.asarray(obs, dtype=np.float64)
        except (TypeError, ValueError):
            raise ObservationError(f"{self.name}: expected numbers, got {obs!r}") from None
        if x.size != self.size:
            raise ObservationError(
                f"{self.name}: expected shape {self.shape} ({self.size} values), got {x.shape}"
            )
        x = x.ravel()
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise ObservationError(f"{self.name}[{int(bad[0])}]: {x[bad[0]]} is not finite")
        if self.clip:
            x = np.clip(x, self.low, self.high)
        else:
            bad = np.flatnonzero((x < self.low) | (x > self.high))
            if bad.size:
                i = int(bad[0])
                raise ObservationError(
                    f"{self.name}[{i}]: {x[i]:g} is outside [{self.low[i]:g}, {self.high[i]:g}] "
                    "(build the encoder with clip=True to clip instead)"
                )
        u = (x - self.low) / (self.high - self.low)  # in [0, 1]
        out = np.zeros((self.size, self.bins))
        rows = np.arange(self.size)
        if self.mode == "bins":
            out[rows, np.minimum((u * self.bins).astype(np.int64), self.bins - 1)] = 1.0
        else:
            pos = u * (self.bins - 1)
            left = np.minimum(np.floor(pos).astype(np.int64), self.bins - 2)
            w = pos - left  # membership of the right centre
            out[rows, left] = 1.0 - w
            out[rows, left + 1] = np.maximum(out[rows, left + 1], w)
        return out.ravel()


class ConcatEncoder(Encoder):
    """Several encoders' features, concatenated (Tuple and Dict spaces)."""

    def __init__(self, parts: Sequence[tuple[Any, Encoder]]) -> None:
        self.parts = list(parts)
        self.n_features = sum(e.n_features for _, e in self.parts)

    def encode(self, obs: Any) -> np.ndarray:
        return np.concatenate([e.encode(obs[k]) for k, e in self.parts])


def encoder_for(
    space: Any,
    *,
    bins: int = 8,
    mode: str = "bins",
    low: Any = None,
    high: Any = None,
    clip: bool = False,
    name: str = "observation",
) -> Encoder:
    """The encoder of a Gymnasium observation space (see the module docstring)."""
    spaces = _spaces()
    if isinstance(space, spaces.Discrete):
        return DiscreteEncoder(int(space.n), int(space.start), name=name)
    if isinstance(space, spaces.MultiDiscrete):
        return MultiDiscreteEncoder(space.nvec, space.start, name=name)
    if isinstance(space, spaces.MultiBinary):
        n = int(np.prod(space.shape))
        return MultiDiscreteEncoder([2] * n, name=name)
    if isinstance(space, spaces.Box):
        lo = space.low if low is None else np.broadcast_to(low, space.shape)
        hi = space.high if high is None else np.broadcast_to(high, space.shape)
        return BoxEncoder(lo, hi, shape=space.shape, bins=bins, mode=mode, clip=clip, name=name)
    if isinstance(space, spaces.Tuple):
        return ConcatEncoder(
            [
                (i, encoder_for(s, bins=bins, mode=mode, clip=clip, name=f"{name}[{i}]"))
                for i, s in enumerate(space.spaces)
            ]
        )
    if isinstance(space, spaces.Dict):
        return ConcatEncoder(
            [
                (k, encoder_for(s, bins=bins, mode=mode, clip=clip, name=f"{name}[{k!r}]"))
                for k, s in space.spaces.items()
            ]
        )
    raise TypeError(
        f"{name}: no encoder for {type(space).__name__} spaces (Discrete, "
        "MultiDiscrete, MultiBinary, Box, Tuple and Dict are supported)"
    )


class ActionMap:
    """Env actions of a ``Discrete`` / ``MultiDiscrete`` space <-> N one-hot binary actions."""

    def __init__(self, space: Any, *, noop: Any = None) -> None:
        spaces = _spaces()
        if isinstance(space, spaces.Discrete):
            self.nvec = np.array([int(space.n)])
            self.start = np.array([int(space.start)])
            self.multi = False
        elif isinstance(space, spaces.MultiDiscrete):
            self.nvec = np.asarray(space.nvec, dtype=np.int64).ravel()
            self.start = np.asarray(space.start, dtype=np.int64).ravel()
            self.shape = space.nvec.shape
            self.multi = True
        else:
            raise TypeError(
                f"actions: {type(space).__name__} spaces cannot be mapped to binary "
                "actions (Discrete and MultiDiscrete can)"
            )
        n = math.prod(int(v) for v in self.nvec)
        if n > MAX_ACTIONS:
            raise ValueError(
                f"actions: {n} combinations of {self.nvec.tolist()} is more than "
                f"MAX_ACTIONS = {MAX_ACTIONS}"
            )
        self.n_actions = n
        self.noop = None if noop is None else self.index(noop)

    def index(self, action: Any) -> int:
        """The one-hot index of an env action."""
        x = np.asarray(action, dtype=np.int64).ravel() - self.start
        if x.size != self.nvec.size or (x < 0).any() or (x >= self.nvec).any():
            raise ActionError(f"action {action!r} is not in the action space")
        return int(np.ravel_multi_index(tuple(x), tuple(self.nvec)))

    def to_binary(self, action: Any) -> np.ndarray:
        """The N-length 0/1 vector of an env action."""
        a = np.zeros(self.n_actions, dtype=np.int64)
        a[self.index(action)] = 1
        return a

    def to_env(self, actions: Any) -> Any:
        """The env action of an N-length 0/1 vector with exactly one 1 (or none: ``noop``)."""
        a = np.asarray(actions).ravel()
        if a.shape != (self.n_actions,):
            raise ActionError(f"actions: expected {self.n_actions} values, got {a.shape}")
        on = np.flatnonzero(a)
        if on.size == 0:
            if self.noop is None:
                raise ActionError(
                    "actions: all zero ('do nothing'), and this env has no such action: use a "
                    "planner that always acts (Planner, or CuriousPlanner(allow_nothing=False)) "
                    "or give ActionMap a noop="
                )
            j = self.noop
        elif on.size > 1:
            raise ActionError(f"actions: {on.size} actions set ({on.tolist()}); the env takes one")
        else:
            j = int(on[0])
        x = np.array(np.unravel_index(j, tuple(self.nvec))) + self.start
        if not self.multi:
            return int(x[0])
        return x.reshape(self.shape)


class GymAdapter:
    """An env's observation encoder and action map (see :func:`encoder_for`, :class:`ActionMap`)."""

    def __init__(
        self,
        env: Any,
        *,
        encoder: Encoder | None = None,
        actions: ActionMap | None = None,
        **encoder_options: Any,
    ) -> None:
        self.encoder = encoder or encoder_for(env.observation_space, **encoder_options)
        self.actions = actions or ActionMap(env.action_space)

    @property
    def n_features(self) -> int:
        return self.encoder.n_features

    @property
    def n_actions(self) -> int:
        return self.actions.n_actions

    def dimensions(self) -> dict[str, int]:
        """Keywords for ``AdminClient.create``: ``n_features``, ``n_actions``, ``n_rewards=1``."""
        return {"n_features": self.n_features, "n_actions": self.n_actions, "n_rewards": 1}


def _takes_end(method: Any) -> bool:
    try:
        return "end" in inspect.signature(method).parameters
    except (TypeError, ValueError):
        return False


def observe(agent: Any, sensors: Any, rewards: Any = None, *, end: bool = False) -> int:
    """``agent.observe(sensors, rewards, end=end)``; without ``end`` support the
    observation goes out plain (its traces then carry into the next episode)."""
    if end and _takes_end(agent.observe):
        return int(agent.observe(sensors, rewards, end=True))
    return int(agent.observe(sensors, rewards))


def _choose(planner: Any, prediction: Any, sensors: np.ndarray) -> Any:
    """``planner.choose(prediction, sensors)`` if it takes the sensors, else without."""
    if getattr(planner, "wants_sensors", False):
        return planner.choose(prediction, sensors)
    return planner.choose(prediction)


class Returns(list):
    """Per-episode returns (a list of floats) with ``lengths`` (steps per episode),
    ``steps`` (env steps taken) and ``partial`` (the return of the unfinished episode)."""

    def __init__(self) -> None:
        super().__init__()
        self.lengths: list[int] = []
        self.steps = 0
        self.partial = 0.0


def run(
    env: Any,
    instance: Any,
    planner: Any,
    steps: int,
    *,
    adapter: GymAdapter | None = None,
    seed: int | None = None,
    progress: bool = True,
    outcomes: bool | None = None,
    desc: str | None = None,
    **client_options: Any,
) -> Returns:
    """Run ``env`` for ``steps`` env steps, choosing each action with ``planner`` from the
    instance's predictions; returns the finished episodes' returns (:class:`Returns`).

    ``instance``: an open :class:`~clients.agent.AgentClient` (or anything with its
    ``observe`` / ``predict`` / ``act``), or an instance name, opened here with
    ``client_options`` (``connect=``, ...). The instance must have the adapter's
    dimensions (checked when the client knows them) and one reward channel: the env's
    reward, sent with the next observation (the protocol's place for it). ``seed`` seeds
    the first ``env.reset``. ``outcomes``: ask ``predict`` for outcomes (default: if the
    planner has ``wants_outcomes`` true). A progress bar (tqdm) shows the episodes and the
    mean return of the last 20 unless ``progress=False``.
    """
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 0:
        raise ValueError(f"steps: expected an integer >= 0, got {steps!r}")
    adapter = adapter or GymAdapter(env)
    if isinstance(instance, str):
        from .agent import AgentClient

        with AgentClient(instance, **client_options) as agent:
            return run(
                env,
                agent,
                planner,
                steps,
                adapter=adapter,
                seed=seed,
                progress=progress,
                outcomes=outcomes,
                desc=desc,
            )
    agent = instance
    dims = getattr(agent, "dims", None)
    if dims is not None:
        want = (adapter.n_features, adapter.n_actions, 1)
        if tuple(int(d) for d in dims) != want:
            raise ValueError(
                f"instance dimensions (n_features, n_actions, n_rewards) = {tuple(dims)}, but "
                f"this env needs {want}: create it with adapter.dimensions()"
            )
    if outcomes is None:
        outcomes = bool(getattr(planner, "wants_outcomes", False))
    from tqdm import tqdm  # type: ignore[import-untyped]  # no stubs; an optional extra

    returns = Returns()
    bar = tqdm(
        total=steps,
        desc=desc or getattr(env.spec, "id", None) or "run",
        disable=not progress,
        unit="step",
        leave=False,
        mininterval=0.5,
    )
    try:
        obs, _ = env.reset(seed=seed)
        reward: float | None = None
        total, length = 0.0, 0
        for _ in range(steps):
            sensors = adapter.encoder.encode(obs)
            seq = agent.observe(sensors, [reward])
            prediction = agent.predict(min_seq=seq, outcomes=outcomes)
            actions = _choose(planner, prediction, sensors)
            env_action = adapter.actions.to_env(actions)
            agent.act(actions)
            obs, r, terminated, truncated, _ = env.step(env_action)
            reward = float(r)
            total += reward
            length += 1
            returns.steps += 1
            if terminated or truncated:
                observe(agent, adapter.encoder.encode(obs), [reward], end=True)
                returns.append(total)
                returns.lengths.append(length)
                total, length, reward = 0.0, 0, None
                obs, _ = env.reset()
                if progress:
                    recent = returns[-20:]
                    bar.set_postfix(
                        episodes=len(returns), ret=f"{sum(recent) / len(recent):.3g}", refresh=False
                    )
            bar.update(1)
        if reward is not None:
            # Deliver the last action's reward, so the model has seen everything that happened.
            agent.observe(adapter.encoder.encode(obs), [reward])
        returns.partial = total
    finally:
        bar.close()
    return returns
