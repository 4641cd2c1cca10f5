"""``fnc plot``: pictures of what an instance has learned, as PNG files.

::

    data = collect("robot1", connect="tcp/127.0.0.1:7447", window=5.0)   # numbers only
    paths = render(data, Path("plots"))         # needs matplotlib (extra `plot`)

Everything comes from read-only queries any planner may make (SPEC sections 5 and 6), so
plotting never changes the model:

- **Q per feature and action** (``q.png``): for each feature ``i`` a what-if predict with
  the one-hot vector ``e_i`` as sensors; row ``i`` is its ``rewards`` (N actions, then
  do-nothing and average).
- **Uncertainty per feature and action** (``uncertainty.png``): the ``uncertainties`` of
  the same predicts.
- **Strongest transitions** (``transitions.png``): the largest ``outcomes[j][k]`` of
  those predicts over the real actions ``j``: "feature i, action j -> feature k" with
  the predicted activation of k.
- **Reward curve** (``rewards.png``): the rewards carried by the step messages published
  on ``fnc/<name>/step`` while plotting (for ``window`` seconds), per channel against
  seq, with a running mean. It shows what agents sent in that window (a step the service
  refused is drawn too); with no agent running it says so instead of drawing an empty
  axis.

At most ``max_features`` features (the first ones) are queried and drawn; the titles say
when some were left out.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Unpack

import numpy as np

from protocol import codec, keys, messages, replies
from protocol.errors import InvalidError

from .config import ConnectionKwargs, ConnectionOptions
from .planner_client import PlannerClient
from .transport import declare_callback

__all__ = [
    "PlotData",
    "collect",
    "render",
    "transitions",
    "PlotExtraMissing",
    "require_matplotlib",
    "FILES",
]

#: The files :func:`render` writes, in order.
FILES = ("q.png", "uncertainty.png", "transitions.png", "rewards.png")
#: Features queried and drawn at most, by default (one predict each).
MAX_FEATURES = 64
#: Transitions drawn in ``transitions.png``.
TOP_TRANSITIONS = 20
#: Outcome values kept in :attr:`PlotData.outcomes` at most (32 MB of float64); beyond,
#: only the strongest transitions are kept, found row by row.
OUTCOME_CELLS = 4_000_000


class PlotExtraMissing(ImportError):
    """matplotlib is not installed: ``pip install 'fnc-service[plot]'``."""


@dataclass
class PlotData:
    """The numbers behind the figures (what the tests compare with the predictions)."""

    name: str
    n_features: int
    n_actions: int
    feature_labels: list[str]  # the instance's feature_names, else "f0", "f1", ...
    action_labels: list[str]  # "a0" ... "a{N-1}", "nothing", "average"
    reward_names: list[str]
    features: list[int]  # which features were queried (rows of the arrays)
    q: np.ndarray  # (len(features), N+2): predict(e_i).rewards
    uncertainty: np.ndarray  # (len(features), N+2): predict(e_i).uncertainties
    #: (len(features), N+2, M): predict(e_i).outcomes; None when that would pass
    #: OUTCOME_CELLS floats (large M): then only ``strongest`` is kept.
    outcomes: np.ndarray | None
    seq: int | None  # the instance's seq the predicts reflect (the last one)
    window: float = 0.0  # seconds the step messages were watched
    steps: list[tuple[int, list[float]]] = field(default_factory=list)  # (seq, rewards)
    #: The TOP_TRANSITIONS strongest (i, j, k, value), as :func:`transitions` ranks them.
    strongest: list[tuple[int, int, int, float]] = field(default_factory=list)

    @property
    def partial(self) -> bool:
        return len(self.features) < self.n_features


def transitions(data: PlotData, top: int = TOP_TRANSITIONS) -> list[tuple[int, int, int, float]]:
    """The ``top`` strongest ``(feature i, action j, outcome feature k, value)`` over the
    real actions, largest first (ties: by i, j, k); values <= 0 are left out. Without
    the full outcome table (large M), the ones :func:`collect` kept."""
    if data.outcomes is None:
        return data.strongest[:top]
    rows: list[tuple[float, int, int, int]] = []
    for r, i in enumerate(data.features):
        rows = _strongest(rows, data.outcomes[r], i, data.n_actions, top)
    return [(i, j, k, -neg) for neg, i, j, k in rows]


def _strongest(
    best: list[tuple[float, int, int, int]], outcomes: np.ndarray, i: int, n: int, top: int
) -> list[tuple[float, int, int, int]]:
    """``best`` (sorted ``(-value, i, j, k)``) merged with feature ``i``'s outcomes."""
    real = np.asarray(outcomes[:n], dtype=np.float64)
    flat = real.ravel()
    if flat.size > top:  # only the row's own `top` largest can enter the ranking
        cut = np.partition(flat, flat.size - top)[flat.size - top]
        idx = np.flatnonzero(flat >= cut)
    else:
        idx = np.arange(flat.size)
    m = real.shape[1]
    cand = [(-float(flat[x]), i, int(x // m), int(x % m)) for x in idx if flat[x] > 0]
    return sorted(best + cand)[:top]


def collect(
    name: str,
    *,
    window: float = 3.0,
    max_features: int = MAX_FEATURES,
    connection: ConnectionOptions | None = None,
    **options: Unpack[ConnectionKwargs],
) -> PlotData:
    """Query ``name`` (info, then one what-if predict per feature) and watch its step
    messages for ``window`` seconds (0: no reward curve)."""
    if not isinstance(window, (int, float)) or isinstance(window, bool) or not 0 <= window <= 3600:
        raise InvalidError(f"window: expected seconds in [0, 3600], got {window!r}")
    if type(max_features) is not int or max_features < 1:
        raise InvalidError(f"max_features: expected an int >= 1, got {max_features!r}")
    with PlannerClient(name, connection=connection, **options) as planner:
        steps: dict[int, list[float]] = {}
        lock = threading.Lock()

        def on_step(sample: Any) -> None:
            try:
                step = messages.parse_step(codec.decode_map(sample.payload.to_bytes()))
            except InvalidError:
                return  # not a step the service would read either
            if step.sensors is None or step.rewards is None:
                return
            values = [float("nan") if v is None else float(v) for v in step.rewards]
            with lock:
                steps.setdefault(step.seq, values)  # a resend keeps the first

        started = time.monotonic()
        sub = (
            declare_callback(
                lambda: planner.session.declare_subscriber(
                    keys.step(planner.name, planner.prefix), on_step
                )
            )
            if window > 0
            else None
        )
        try:
            info = planner.info()
            m, n, k = replies.dims_from_info(info)
            features = list(range(min(m, max_features)))
            q = np.zeros((len(features), n + 2))
            unc = np.zeros((len(features), n + 2))
            keep = len(features) * (n + 2) * m <= OUTCOME_CELLS
            out = np.zeros((len(features), n + 2, m)) if keep else None
            best: list[tuple[float, int, int, int]] = []
            seq = None
            for r, i in enumerate(features):
                onehot = np.zeros(m)
                onehot[i] = 1.0
                p = planner.predict(onehot, outcomes=True)
                q[r], unc[r] = p.rewards, p.uncertainties
                if out is not None:
                    out[r] = p.outcomes
                best = _strongest(best, p.outcomes, i, n, TOP_TRANSITIONS)
                seq = p.seq
            rest = window - (time.monotonic() - started)
            if rest > 0:
                time.sleep(rest)
        finally:
            if sub is not None:
                sub.undeclare()
    names = info.get("feature_names")
    feature_labels = (
        [str(s) for s in names]
        if isinstance(names, list) and len(names) == m
        else [f"f{i}" for i in range(m)]
    )
    rnames = info.get("reward_names")
    reward_names = (
        [str(s) for s in rnames]
        if isinstance(rnames, list) and len(rnames) == k
        else [str(c) for c in range(k)]
    )
    with lock:
        observed = sorted(steps.items())
    return PlotData(
        name=name,
        n_features=m,
        n_actions=n,
        feature_labels=feature_labels,
        action_labels=[f"a{j}" for j in range(n)] + ["nothing", "average"],
        reward_names=reward_names,
        features=features,
        q=q,
        uncertainty=unc,
        outcomes=out,
        seq=seq,
        window=float(window),
        steps=observed,
        strongest=[(i, j, kk, -neg) for neg, i, j, kk in best],
    )


# ---------------------------------------------------------------------- figures
def require_matplotlib() -> None:
    """Raise :class:`PlotExtraMissing` (naming the extra) if matplotlib cannot be used."""
    try:
        import matplotlib.figure  # noqa: F401
    except ImportError as exc:
        raise PlotExtraMissing(
            "fnc plot needs matplotlib, which is not installed: pip install "
            "'fnc-service[plot]' (or pip install matplotlib)"
        ) from exc


def _pyplot_free_figure(**kwargs: Any) -> Any:
    require_matplotlib()
    from matplotlib.figure import Figure

    return Figure(**kwargs)  # no pyplot: no global state, no display needed


def render(data: PlotData, out_dir: Path | str, *, dpi: int = 110) -> list[Path]:
    """Write the four PNGs of :data:`FILES` into ``out_dir`` (created); their paths."""
    out_dir = Path(out_dir)
    require_matplotlib()  # the extra's error before any directory is made
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fname, draw in zip(FILES, (_q, _uncertainty, _transitions, _rewards), strict=True):
        fig = draw(data)
        path = out_dir / fname
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        paths.append(path)
    return paths


def _title(data: PlotData, what: str) -> str:
    seq = "no step yet" if data.seq is None else f"seq {data.seq}"
    left = f", features 0-{len(data.features) - 1} of {data.n_features}" if data.partial else ""
    return f"{data.name}: {what} ({seq}{left})"


def _heatmap(
    data: PlotData, values: np.ndarray, what: str, cbar: str, cmap: str, centered: bool
) -> Any:
    rows, cols = values.shape
    fig = _pyplot_free_figure(figsize=(max(5.5, 0.9 * cols + 3), max(3.0, 0.38 * rows + 1.8)))
    ax = fig.add_subplot()
    if centered:
        lim = float(np.max(np.abs(values))) or 1.0
        im = ax.imshow(values, cmap=cmap, vmin=-lim, vmax=lim, aspect="auto")
    else:
        im = ax.imshow(values, cmap=cmap, norm=_positive_norm(values), aspect="auto")
    ax.set_xticks(range(cols), data.action_labels)
    ax.set_yticks(range(rows), [data.feature_labels[i] for i in data.features])
    ax.set_xlabel("action (nothing, average: the model's internal actions)")
    ax.set_ylabel("feature (what-if: only this one active)")
    ax.axvline(data.n_actions - 0.5, color="black", linewidth=1.5)
    ax.set_title(_title(data, what), fontsize=11)
    if rows * cols <= 240:
        norm = im.norm
        for r in range(rows):
            for c in range(cols):
                v = values[r, c]
                level = float(np.clip(norm(v), 0.0, 1.0))
                # White on the dark ends of the map: both ends of RdBu, the low end of viridis.
                dark = (level > 0.7 or level < 0.3) if centered else level < 0.6
                ax.text(
                    c,
                    r,
                    f"{v:.3g}",
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if dark else "black",
                )
    fig.colorbar(im, ax=ax, label=cbar)
    return fig


def _positive_norm(values: np.ndarray) -> Any:
    """Linear colours from 0, or logarithmic ones when the values span more than 20x (the
    do-nothing column's uncertainty of 1 would otherwise flatten every other cell)."""
    from matplotlib.colors import LogNorm, Normalize

    top = float(np.max(values)) if values.size else 0.0
    positive = values[values > 0]
    if top <= 0 or positive.size == 0:
        return Normalize(vmin=0.0, vmax=1.0)
    low = float(positive.min())
    if top / low > 20:
        return LogNorm(vmin=low, vmax=top, clip=True)
    return Normalize(vmin=0.0, vmax=top)


def _q(data: PlotData) -> Any:
    return _heatmap(data, data.q, "predicted reward Q", "predicted reward", "RdBu", True)


def _uncertainty(data: PlotData) -> Any:
    return _heatmap(
        data, data.uncertainty, "uncertainty (eq 9-10)", "uncertainty", "viridis", False
    )


def _transitions(data: PlotData) -> Any:
    top = transitions(data)
    fig = _pyplot_free_figure(figsize=(8.0, max(2.5, 0.34 * max(len(top), 1) + 1.5)))
    ax = fig.add_subplot()
    ax.set_title(_title(data, "strongest transitions"), fontsize=11)
    if not top:
        ax.text(
            0.5,
            0.5,
            "no transition learned yet\n(every predicted outcome is 0)",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
        ax.set_axis_off()
        return fig
    labels = [
        f"{data.feature_labels[i]}  --{data.action_labels[j]}-->  {data.feature_labels[k]}"
        for i, j, k, _ in top
    ]
    values = [v for *_, v in top]
    ypos = np.arange(len(top))
    ax.barh(ypos, values, color="tab:blue")
    ax.set_yticks(ypos, labels, fontsize=9)
    ax.invert_yaxis()
    ax.set_xlabel("predicted activation of the outcome feature")
    for y, v in zip(ypos, values, strict=True):
        ax.text(v, y, f" {v:.3g}", va="center", fontsize=8)
    ax.set_xlim(0, max(values) * 1.15)
    return fig


def _rewards(data: PlotData) -> Any:
    fig = _pyplot_free_figure(figsize=(8.0, 4.0))
    ax = fig.add_subplot()
    ax.set_title(
        f"{data.name}: rewards of the steps sent in {data.window:g} s of watching", fontsize=11
    )
    if not data.steps:
        why = (
            "the reward curve was not asked for (window 0)"
            if data.window <= 0
            else (
                f"no step with rewards was published on {data.name}/step\nin the "
                f"{data.window:g} s window: run it while the agent runs (--window SECONDS)"
            )
        )
        ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return fig
    seqs = np.array([s for s, _ in data.steps])
    values = np.array([r for _, r in data.steps], dtype=np.float64)
    span = max(1, min(50, len(seqs) // 10))
    for c, cname in enumerate(data.reward_names[: values.shape[1]]):
        (line,) = ax.plot(seqs, values[:, c], ".", markersize=3, alpha=0.45)
        ax.plot(
            seqs,
            _running_mean(values[:, c], span),
            "-",
            color=line.get_color(),
            label=f"{cname} (mean of {span})",
        )
    ax.set_xlabel("step seq")
    ax.set_ylabel("reward")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    return fig


def _running_mean(v: np.ndarray, span: int) -> np.ndarray:
    """Mean of the last ``span`` values at each point (NaN, an absent channel, skipped)."""
    out = np.full(v.shape, np.nan)
    for i in range(len(v)):
        window = v[max(0, i - span + 1) : i + 1]
        window = window[~np.isnan(window)]
        if window.size:
            out[i] = window.mean()
    return out
