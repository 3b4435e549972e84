"""``POETConfig``: POET's hyper-parameters (paper defaults, docs/spec.md §5), validated."""

from __future__ import annotations

import dataclasses

import numpy as np

from poetjax import optimizers
from poetjax.checks import BUDGET_MAX, check_budget, each, field_error, int_at_least, real_in
from poetjax.checks import is_int as _is_int
from poetjax.es import ESConfig
from poetjax.ga import GAConfig

__all__ = ["BUDGET_MAX", "POETConfig"]


@dataclasses.dataclass(frozen=True)
class POETConfig:
    """POET hyper-parameters (paper defaults, docs/spec.md §5). Frozen, hashable (a static jit arg).

    ``score_top_k = None`` scores a population with all its individuals (docs/spec.md §5: "the
    fresh 4-rollout mean of its best individual"); an int k freshly evaluates only the k best by
    stored fitness (cheaper, k evaluations per score). ``proposal_transfer`` additionally trains every
    candidate population for ``proposal_generations`` GA generations in the target environment
    before scoring it (the paper uses direct transfer only). ``budget`` is an optional cap on the
    total number of evaluations of a run (training, transfers and minimal-criterion checks together;
    checked by the runner between generations); ``None`` (the default, as in the paper): no cap, the
    run's length is its number of generations (the runner's ``--generations``, 1000 in the paper:
    the root pair trains as long as a Static run).

    ``optimizer`` picks the agent optimiser of every pair (``poetjax.optimizers``): ``"ga"`` (the
    paper's GA, config ``ga``) or ``"es"`` (OpenAI-ES on the controller with a fixed body, as in
    Wang et al.'s POET, config ``es``; a pair's score is then its mean's fresh fitness, one
    evaluation, and ``score_top_k`` is ignored).
    """

    max_pairs: int = 20
    transfer_every: int = 5
    create_every: int = 40
    repro_threshold: float = 200.0
    mc_low: float = 50.0
    mc_high: float = 300.0
    num_children: int = 20
    max_admitted: int = 2
    archive_capacity: int = 1024
    novelty_k: int = 5
    proposal_transfer: bool = False
    proposal_generations: int = 1
    score_top_k: int | None = None
    budget: int | None = None
    ga: GAConfig = dataclasses.field(default_factory=GAConfig)
    optimizer: str = "ga"
    es: ESConfig = dataclasses.field(default_factory=ESConfig)

    def __post_init__(self):
        bad = field_error(self)

        if not isinstance(self.ga, GAConfig):
            bad("ga", "a poetjax.ga.GAConfig")
        optimizers.check(self.optimizer, self, "POETConfig")
        each(self, bad, ("max_pairs", "transfer_every", "create_every", "num_children", "novelty_k",
                         "proposal_generations"), int_at_least(1), "an int >= 1")
        each(self, bad, ("repro_threshold", "mc_low", "mc_high"), real_in(), "a finite number")
        if not float(self.mc_low) < float(self.mc_high):
            bad("mc_high", f"greater than mc_low = {self.mc_low}")
        hi = min(self.num_children, self.max_pairs)
        if not _is_int(self.max_admitted) or not 1 <= self.max_admitted <= hi:
            bad("max_admitted", f"an int in [1, min(num_children, max_pairs) = {hi}]")
        if not _is_int(self.archive_capacity) or self.archive_capacity < 1 + self.max_admitted:
            bad("archive_capacity", f"an int >= 1 + max_admitted = {1 + self.max_admitted}")
        if not isinstance(self.proposal_transfer, (bool, np.bool_)):
            bad("proposal_transfer", "a bool")
        if self.score_top_k is not None and (not _is_int(self.score_top_k)
                                             or not 1 <= self.score_top_k <= self.ga.pop_size):
            bad("score_top_k", f"None or an int in [1, ga.pop_size = {self.ga.pop_size}]")
        check_budget(bad, self.budget)

    @property
    def score_k(self) -> int:
        """How many evaluations one score costs (GA: individuals evaluated; ES: 1)."""
        opt, ocfg = optimizers.of(self)
        return opt.evaluations_per_score(ocfg, self.score_top_k)

    def archive_bound(self, generations: int | None = None) -> int:
        """Archive rows a run can need at most: the root plus ``max_admitted`` per creation, over
        ``generations`` generations or as many as the budget allows for a single pair (2P
        evaluations each for the GA, 2K + 1 for ES), whichever is fewer. ValueError when neither
        bounds the run."""
        opt, ocfg = optimizers.of(self)
        bounds = [] if generations is None else [int(generations)]
        if self.budget is not None:
            bounds.append(self.budget // opt.evaluations_per_generation(ocfg) + 1)
        if not bounds:
            raise ValueError("archive_bound: the run has neither a generation limit nor a budget")
        return 1 + self.max_admitted * (min(bounds) // self.create_every)
