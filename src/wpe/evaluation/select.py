"""Best-checkpoint selection: which of K candidate policies is best, from as few true rollouts as
a stated confidence allows (`wpe select`).

**Arms and rounds.** An arm is a policy; its value is its success rate averaged over the tasks
(pooled; one task gives the per-task value). One *round* of arm i is episode j of its cell on
every task: scene seed + j, the policy reset with that seed, so round j of every arm sees the
same scenes and the same policy noise (common random numbers). A round's value is the mean of
its T outcomes, in [0, 1], and rounds 0, 1, 2, ... of an arm are i.i.d. draws whose mean is the
arm's value; a round costs T rollouts. A round with an errored episode is spent but left out
of the statistics (errors are assumed independent of the outcome the episode would have had).

**Confidence bounds.** Each arm's bounds are the tighter of two, each at half the arm's share
delta / K: a Bernoulli-KL bound from a Beta(1/2, 1/2) mixture martingale (valid for any [0, 1]
values, tight near 0 and 1; by Ville's inequality it holds at every round count at once, at a
cost of about (log n) / 2 in its threshold) and an empirical-Bernstein bound (Maurer & Pontil
2009, Thm. 4), tight when rounds vary little, e.g. means over tasks a policy always or never
solves; it is made anytime by spending delta / (K n (n + 1)) at n rounds (the sum over n >= 1
of 1 / (n (n + 1)) is 1). So with probability >= 1 - delta every arm's bounds hold at every
round count at once, whatever rule chose which arm to sample and when to stop.

**Allocation (LUCB, Kalyanakrishnan et al. 2012).** Each step samples ``batch`` rounds of the
leader (highest estimate) and of the challenger (highest upper bound among the others). It stops
when an arm's lower bound exceeds every other arm's upper bound minus ``epsilon``: on the event
above, that arm is then within ``epsilon`` of the best, so it is an epsilon-best arm with
probability >= 1 - delta. ``rule="uniform"`` samples every arm alike under the same bounds and
stopping rule: the baseline LUCB saves rollouts against. When the budget is spent first, the
current leader is reported with the confidence its data reach and the arms not ruled out.

**The prior** (world-model values, one per arm in [0, 1]) enters only the allocation: the leader
is picked by the arm's mean with ``prior_weight`` pseudo-rounds at its prior value, and ties
(e.g. arms not sampled yet, in the order they are first sampled) go to the higher prior. The
bounds and the stopping rule use true rounds only, and the guarantee above holds for any
allocation, so a wrong prior costs rollouts, never confidence.

**Resuming.** Stored rounds count from the start (and in the budget); the rule asks for rounds
past them only, and the store runs only episodes it lacks: an interrupted selection started
again with a larger budget re-runs nothing.

**Paired difference.** The best arm and the runner-up are compared on their common rounds (same
scenes and noise) by the mean paired difference, with the same anytime bounds on the
differences (mapped to [0, 1]) at delta shared over all K (K - 1) / 2 pairs, so it holds for
the pair the data picked. Common random numbers shrink it when the two policies' outcomes move
together (its empirical-Bernstein part sees the paired variance).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from wpe.errors import WpeError

if TYPE_CHECKING:
    from wpe.evaluation.evaluate import EvalConfig

RULES = ("lucb", "uniform")
_STEPS, _TOLERANCE = 100, 1e-12  # of the KL bound's search: far below any sampling error
_MAX_ROUNDS = 10**7  # the uniform-allocation estimate gives up past this many rounds per arm


class SelectError(WpeError, ValueError):
    """A selection that cannot run as asked."""


@dataclass(frozen=True)
class SelectConfig:
    budget: int  # true rollouts in all, stored ones included (a round costs one per task)
    confidence: float = 0.9  # 1 - delta: probability of naming an epsilon-best arm when it stops
    epsilon: float = 0.0  # an arm this close to the best counts as best
    batch: int = 1  # rounds added to each sampled arm per step
    rule: str = "lucb"  # or "uniform": every arm alike (the baseline)
    prior_weight: float = 2.0  # pseudo-rounds of the prior in the choice of the leader (allocation only)

    def __post_init__(self) -> None:
        if not 0 < self.confidence < 1:
            raise SelectError(f"confidence must be in (0, 1), got {self.confidence}")
        if not 0 <= self.epsilon < 1:
            raise SelectError(f"epsilon must be in [0, 1), got {self.epsilon}")
        if self.budget < 1 or self.batch < 1:
            raise SelectError(f"budget and batch must be >= 1, got {self.budget}, {self.batch}")
        if self.rule not in RULES:
            raise SelectError(f"rule must be one of {RULES}, got {self.rule!r}")
        if self.prior_weight < 0:
            raise SelectError(f"prior_weight must be >= 0, got {self.prior_weight}")

    @property
    def delta(self) -> float:
        return 1 - self.confidence


# --- confidence bounds --------------------------------------------------------------------


def _kl(p: float, q: float) -> float:
    """Bernoulli KL divergence kl(p || q), 0 log 0 = 0."""
    out = 0.0
    if p > 0:
        out += p * math.log(p / q) if q > 0 else math.inf
    if p < 1:
        out += (1 - p) * math.log((1 - p) / (1 - q)) if q < 1 else math.inf
    return out


def _kl_inverse(mean: float, x: float, upper: bool) -> float:
    """The farthest q from ``mean`` (above it if ``upper``) with kl(mean || q) <= x, from outside:
    Newton steps on the convex kl from the far side land between the root and the far side, so
    every iterate is a valid (outward) bound; a step that leaves the bracket bisects instead."""
    reach = math.sqrt(x / 2)  # Pinsker: kl >= 2 (q - mean)^2, so the root is within reach
    inside, outside = mean, (min(1.0, mean + reach) if upper else max(0.0, mean - reach))
    if _kl(mean, outside) <= x:
        return outside
    for _ in range(_STEPS):
        gap = _kl(mean, outside) - x  # > 0
        slope = (outside - mean) / (outside * (1 - outside)) if 0 < outside < 1 else 0.0
        q = outside - gap / slope if slope else math.nan
        if not min(inside, outside) < q < max(inside, outside):
            q = (inside + outside) / 2
        if _kl(mean, q) > x:
            outside = q
        else:
            inside = q
        if abs(outside - inside) < _TOLERANCE or gap < _TOLERANCE:
            break
    return outside


def _entropy(p: float) -> float:
    return -sum(q * math.log(q) for q in (p, 1 - p) if q > 0)


def _log_beta(a: float, b: float) -> float:
    return math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)


@lru_cache(maxsize=1 << 16)
def arm_bounds(mean: float, variance: float, n: int, delta: float) -> tuple[float, float]:
    """Lower and upper bounds on the mean of i.i.d. [0, 1] values from ``n`` of them (their mean and
    sample variance) that hold at every n at once with probability >= 1 - ``delta`` (an arm's
    share of the selection's delta): half of it to each of two bounds, the tighter one taken."""
    if n == 0:
        return 0.0, 1.0
    # Beta(1/2, 1/2) mixture of Bernoulli likelihood ratios: a nonnegative supermartingale for any
    # [0, 1] values of mean ``value`` (the ratio is convex in each value, so below its chord), so
    # by Ville's inequality it ever reaches 2 / delta with probability <= delta / 2. Below that
    # level lies exactly kl(mean || value) < x.
    s = mean * n
    x = (math.log(2 / delta) + _log_beta(0.5, 0.5) - _log_beta(0.5 + s, 0.5 + n - s)) / n - _entropy(mean)
    low, high = _kl_inverse(mean, x, upper=False), _kl_inverse(mean, x, upper=True)
    if n >= 2:  # empirical Bernstein, each side at d / 4 at this n: log(2 / (d / 4))
        d = delta / (n * (n + 1))  # this n's share: the sum over n >= 1 of 1 / (n (n + 1)) is 1
        log_term = math.log(8 / d)
        radius = math.sqrt(2 * variance * log_term / n) + 7 * log_term / (3 * (n - 1))
        low, high = max(low, mean - radius), min(high, mean + radius)
    return low, high


@dataclass
class ArmStats:
    """Running sums of an arm's valid rounds."""

    n: int = 0
    total: float = 0.0
    squares: float = 0.0
    errors: int = 0  # rounds with an errored episode

    def add(self, value: float | None) -> None:
        if value is None:
            self.errors += 1
            return
        self.n += 1
        self.total += value
        self.squares += value * value

    @property
    def mean(self) -> float:
        return self.total / self.n if self.n else math.nan

    @property
    def variance(self) -> float:
        if self.n < 2:
            return 0.0  # unused: the empirical-Bernstein bound needs two rounds
        return max(0.0, (self.squares - self.total * self.mean) / (self.n - 1))

    def bounds(self, delta: float, n: int | None = None) -> tuple[float, float]:
        """Bounds from this arm's mean and variance at its own round count, or at ``n`` rounds."""
        if not self.n:  # no valid round: no bounds beyond [0, 1]
            return 0.0, 1.0
        return arm_bounds(self.mean, self.variance, self.n if n is None else n, delta)


def _stats(values: Sequence[float | None]) -> ArmStats:
    s = ArmStats()
    for v in values:
        s.add(v)
    return s


# --- the rule -----------------------------------------------------------------------------


class Arms(Protocol):
    """What `select_best` samples: arm i's rounds 0, 1, ..., each one value in [0, 1] (None: errored)."""

    names: tuple[str, ...]
    cost: int  # rollouts per round

    def rounds(self) -> list[list[float | None]]:
        """Every arm's rounds so far, in order."""
        ...

    def extend(self, targets: dict[int, int]) -> None:
        """Grow arm i to ``targets[i]`` rounds."""
        ...


@dataclass
class PairedDifference:
    """Mean paired difference best - runner-up over their common rounds (same seeds)."""

    best: str
    other: str
    pairs: int
    mean: float
    low: float
    high: float


@dataclass
class Selection:
    arms: tuple[str, ...]
    rounds: list[int]  # rounds per arm, errored ones included
    errors: list[int]  # of those, rounds with an errored episode
    means: list[float]
    low: list[float]  # bounds at the stated confidence
    high: list[float]
    best: int  # the arm identified, or the current leader if not
    identified: bool  # stopped with the stated confidence
    confidence: float  # stated
    confidence_reached: float  # the highest confidence at which the data single out ``best`` (0: none)
    epsilon: float
    unresolved: list[int]  # arms not ruled out against ``best``
    rollouts: int  # true rollouts the decision rests on (rounds x tasks)
    ran: int  # of those, run by this call (the rest were stored)
    budget: int
    rule: str
    # Rollouts a uniform allocation would need for the same decision, were the arms' means and
    # variances those measured (a plug-in estimate); None: they would never separate.
    uniform_rollouts: int | None
    paired: PairedDifference | None
    prior: list[float] | None = None
    cost: int = 1  # rollouts per round

    @property
    def best_name(self) -> str:
        return self.arms[self.best]

    def to_dict(self) -> dict:
        def num(x: float) -> float | None:
            return None if math.isnan(x) else x

        out = asdict(self)
        out.update(means=[num(m) for m in self.means], best_name=self.best_name)
        if self.paired is not None:
            out["paired"]["mean"] = num(self.paired.mean)
        return out


class Selector:
    """The state of a selection over K arms: their stats, bounds and the next rounds to sample."""

    def __init__(self, k: int, cfg: SelectConfig, prior: Sequence[float] | None = None):
        if prior is not None and (len(prior) != k or not all(0 <= p <= 1 for p in prior)):
            raise SelectError(f"prior: need {k} values in [0, 1], got {list(prior)}")
        self.k, self.cfg = k, cfg
        self.prior = None if prior is None else [float(p) for p in prior]
        self.stats = [ArmStats() for _ in range(k)]
        self.values: list[list[float | None]] = [[] for _ in range(k)]

    def add(self, arm: int, values: Sequence[float | None]) -> None:
        for v in values:
            self.stats[arm].add(v)
            self.values[arm].append(v)

    def rounds(self, arm: int) -> int:
        return len(self.values[arm])

    def bounds(self, delta: float | None = None) -> list[tuple[float, float]]:
        share = (self.cfg.delta if delta is None else delta) / self.k
        return [s.bounds(share) for s in self.stats]

    def _prior(self, arm: int) -> float:
        return 0.5 if self.prior is None else self.prior[arm]

    def score(self, arm: int) -> float:
        """The allocation's estimate: the mean with ``prior_weight`` pseudo-rounds at the prior."""
        s, w = self.stats[arm], self.cfg.prior_weight if self.prior is not None else 0.0
        return (s.total + w * self._prior(arm)) / (s.n + w) if s.n + w > 0 else self._prior(arm)

    def leader(self) -> int:
        """The arm with the highest empirical mean (ties: higher prior, then lower index)."""
        key = [(s.mean if s.n else -1.0, self._prior(i), -i) for i, s in enumerate(self.stats)]
        return max(range(self.k), key=key.__getitem__)

    def _margin(self, arm: int, bounds: list[tuple[float, float]]) -> float:
        """How far ``arm``'s lower bound clears the others' upper bounds minus epsilon (> 0: separated)."""
        return bounds[arm][0] - max(b[1] for j, b in enumerate(bounds) if j != arm) + self.cfg.epsilon

    def identified(self) -> int | None:
        """The arm singled out at the stated confidence, or None."""
        bounds = self.bounds()
        arm = max(range(self.k), key=lambda i: (self._margin(i, bounds), -i))
        return arm if self._margin(arm, bounds) > 0 else None

    def allocate(self, room: int) -> list[int]:
        """Up to ``room`` next rounds (an arm repeated once per round)."""
        by_score = sorted(range(self.k), key=lambda i: (-self.score(i), i))
        if self.cfg.rule == "uniform":
            arms = sorted(by_score, key=self.rounds)  # fewest rounds first, stable by score
        else:
            h = by_score[0]
            bounds = self.bounds()
            challenger = max((j for j in by_score if j != h), key=lambda j: (bounds[j][1], -by_score.index(j)))
            arms = sorted([h, challenger], key=self.rounds)
        order = [a for _ in range(self.cfg.batch) for a in arms]
        return order[:room]

    def confidence_reached(self, arm: int) -> float:
        """The highest confidence at which ``arm`` is singled out by these data (0 if at none)."""
        if self._margin(arm, self.bounds(1.0)) <= 0:
            return 0.0
        lo, hi = math.log(1e-16), 0.0  # log delta: separated at hi, maybe not at lo
        if self._margin(arm, self.bounds(math.exp(lo))) > 0:
            return 1.0
        for _ in range(30):  # to 3e-8 in log delta
            mid = (lo + hi) / 2
            if self._margin(arm, self.bounds(math.exp(mid))) > 0:
                hi = mid
            else:
                lo = mid
        return 1 - math.exp(hi)

    def uniform_rounds(self, arm: int) -> int | None:
        """Rounds per arm at which ``arm`` would be singled out if every arm had that many rounds at
        its present mean and variance; None if at no count up to _MAX_ROUNDS."""
        share = self.cfg.delta / self.k

        def separated(n: int) -> bool:
            bounds = [s.bounds(share, n) for s in self.stats]
            return self._margin(arm, bounds) > 0

        if any(s.n == 0 for s in self.stats):
            return None
        lo, hi = 0, 1
        while not separated(hi):
            lo, hi = hi, hi * 2
            if hi > _MAX_ROUNDS:
                return None
        while hi - lo > 1:  # the bounds narrow as n grows: the first separating count
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if separated(mid) else (mid, hi)
        return hi

    def paired(self, best: int, names: Sequence[str]) -> PairedDifference | None:
        """Best minus the runner-up (highest mean of the others) over their common valid rounds."""
        others = [j for j in range(self.k) if j != best and self.stats[j].n]
        if not others:
            return None
        other = max(others, key=lambda j: (self.stats[j].mean, -j))
        diffs = [a - b for a, b in zip(self.values[best], self.values[other]) if a is not None and b is not None]
        if not diffs:
            return None
        # Differences in [-1, 1] mapped to [0, 1]; delta shared over the K (K - 1) / 2 pairs.
        s = _stats([(d + 1) / 2 for d in diffs])
        low, high = s.bounds(self.cfg.delta / (self.k * (self.k - 1) / 2))
        return PairedDifference(names[best], names[other], len(diffs), 2 * s.mean - 1, 2 * low - 1, 2 * high - 1)


def select_best(arms: Arms, cfg: SelectConfig, prior: Sequence[float] | None = None) -> Selection:
    """Sample ``arms`` by ``cfg.rule`` until one is singled out at ``cfg.confidence`` or the budget is
    spent; rounds already in ``arms`` count from the start and are never asked for again."""
    k, cost = len(arms.names), arms.cost
    if k < 2:
        raise SelectError(f"select needs at least two policies, got {k}")
    if len(set(arms.names)) < k:
        twice = sorted({n for n in arms.names if arms.names.count(n) > 1})
        raise SelectError(f"the same policy is given twice: {twice}")
    if cfg.budget < k * cost:
        raise SelectError(
            f"budget {cfg.budget} is less than one round of every policy: {k} policies x {cost} tasks = {k * cost}"
        )
    sel = Selector(k, cfg, prior)

    def sync() -> int:
        """Take in the rounds ``arms`` has past those seen; returns the rounds seen in all."""
        for i, values in enumerate(arms.rounds()):
            sel.add(i, values[sel.rounds(i) :])
        return sum(sel.rounds(i) for i in range(k))

    seen = start = sync()
    while sel.identified() is None:
        room = cfg.budget // cost - seen
        if room <= 0:
            break
        targets: dict[int, int] = {}
        for arm in sel.allocate(room):
            targets[arm] = targets.get(arm, sel.rounds(arm)) + 1
        arms.extend(targets)
        now = sync()
        if now <= seen:
            raise SelectError(
                f"no new rounds came back for {[arms.names[i] for i in targets]}: another evaluation of the "
                "store may hold their episodes; run select again when it is done"
            )
        seen = now
    found = sel.identified()
    best = sel.leader() if found is None else found
    bounds = sel.bounds()
    unresolved = [j for j in range(k) if j != best and bounds[j][1] - cfg.epsilon >= bounds[best][0]]
    uniform = sel.uniform_rounds(best)
    return Selection(
        arms=tuple(arms.names),
        rounds=[sel.rounds(i) for i in range(k)],
        errors=[s.errors for s in sel.stats],
        means=[s.mean for s in sel.stats],
        low=[b[0] for b in bounds],
        high=[b[1] for b in bounds],
        best=best,
        identified=found is not None,
        confidence=cfg.confidence,
        confidence_reached=sel.confidence_reached(best),
        epsilon=cfg.epsilon,
        unresolved=unresolved,
        rollouts=seen * cost,
        ran=(seen - start) * cost,
        budget=cfg.budget,
        rule=cfg.rule,
        uniform_rollouts=None if uniform is None else uniform * k * cost,
        paired=sel.paired(best, arms.names),
        prior=sel.prior,
        cost=cost,
    )


# --- arms -----------------------------------------------------------------------------------


@dataclass
class SimulatedArms:
    """Arms whose round j is ``draw(i, j)``: synthetic arms of known values, or stored outcomes
    resampled (``benchmarks/select_study.py``)."""

    names: tuple[str, ...]
    draw: Callable[[int, int], float | None]
    cost: int = 1
    values: list[list[float | None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.values = self.values or [[] for _ in self.names]

    def rounds(self) -> list[list[float | None]]:
        return self.values

    def extend(self, targets: dict[int, int]) -> None:
        for i, n in targets.items():
            self.values[i] += [self.draw(i, j) for j in range(len(self.values[i]), n)]


class StoreArms:
    """The candidate policies of an `EvalConfig` as arms in a results store: arm i's round j is
    episode j (scene seed + j) of policy i on every task of ``cfg.tasks``, its value the mean
    outcome over them. Rounds are read from the store (a prefix of complete rounds: episodes of
    later seeds stored by other runs are used once the prefix reaches them) and grown by
    `evaluate`, which runs only the episodes the store lacks. ``cfg.episodes`` is ignored."""

    def __init__(self, store: str | Path, cfg: EvalConfig, progress: bool = False):
        from wpe.evaluation.evaluate import Evaluator, policy_keys
        from wpe.evaluation.store import ResultStore

        self.path, self.cfg, self.progress = Path(store), cfg, progress
        self.specs = tuple(cfg.policies)
        self.names = tuple(policy_keys(self.specs))  # as the store keys them
        self.cost = len(cfg.tasks)
        with ResultStore(self.path) as s:  # every spec is checked now, not after other policies' rollouts
            Evaluator(cfg, s, progress=False).close()

    def rounds(self) -> list[list[float | None]]:
        from wpe.evaluation.store import ResultStore

        c = self.cfg
        with ResultStore(self.path, readonly=True) as store:
            rows = store.results(run_id=c.run_id, env=c.env, reward=c.reward)
        outcome = {(r.key.policy, r.key.task, r.key.seed): r.outcome for r in rows}
        out: list[list[float | None]] = []
        for name in self.names:
            values: list[float | None] = []
            while all((name, t, c.seed + len(values)) in outcome for t in c.tasks):
                got = [outcome[name, t, c.seed + len(values)] for t in c.tasks]
                values.append(None if None in got else sum(got) / len(got))
            out.append(values)
        return out

    def extend(self, targets: dict[int, int]) -> None:
        from wpe.evaluation.evaluate import evaluate

        by_count: dict[int, list[str]] = {}  # arms grown to one count share an evaluation
        for i, n in targets.items():
            by_count.setdefault(n, []).append(self.specs[i])
        for n, specs in sorted(by_count.items()):
            evaluate(replace(self.cfg, policies=tuple(specs), episodes=n), self.path, progress=self.progress)


def store_prior(
    store: str | Path, env: str, reward: str, names: Sequence[str], tasks: Sequence[str], run_id: str | None = None
) -> list[float]:
    """Each policy's value in ``store`` under (env, reward), pooled as the selection pools it: the
    mean over ``tasks`` of each cell's mean success (e.g. world-model values as the prior)."""
    from wpe.evaluation.store import ResultStore, StoreError

    if not Path(store).is_file():
        raise StoreError(f"{store}: no such results store")
    with ResultStore(store, readonly=True) as s:
        cells = s.outcomes(env, reward, run_id)
    values = []
    for name in names:
        means = []
        for task in tasks:
            valid = [o for o in cells.get((name, task), []) if o is not None]
            if not valid:
                raise SelectError(
                    f"prior: {store} has no {env} episodes of policy {name!r} on {task} with reward {reward!r}"
                    + (f" in run {run_id!r}" if run_id else "")
                    + f"; run `wpe evaluate --env {env} --reward ...` for it first"
                )
            means.append(sum(valid) / len(valid))
        values.append(sum(means) / len(means))
    return values
