"""POET with a GA agent-population per environment (docs/spec.md §5, paper §2.1 and §3).

The agent optimiser is ``cfg.optimizer``: the paper's GA (default) or OpenAI-ES on the controller
with a fixed body (Wang et al. 2019; ``poetjax.es``, protocol in ``poetjax.optimizers``). With ES a
slot's "population" is an ``es.ESState`` (one mean, P = 1), a generation costs 2K + 1 evaluations
and a score 1; a copied agent (transfer, admission) gets a fresh optimiser (``es.reset``).

The package, one concern a module (every name is re-exported here: ``poet.step``, ``poet.init``):

    config.py      ``POETConfig`` (validated, frozen, a static jit argument)
    slots.py       row helpers of fixed-capacity pytrees; the padding environment / population
    archive.py     ``Archive``: every admitted environment and its lineage, pure ``new`` /
                   ``insert`` / ``mark_removed`` / ``mark_solved`` / ``to_json``
    state.py       ``POETState`` (pair slots + the archive sub-pytree), ``init``, ``evaluations``
    scoring.py     ``score``; ``CrossResult``: every population scored in every environment
    transfers.py   ``transfer``
    creation.py    ``create_environments`` (children, criteria, admission)
    generation.py  ``train_step``, ``schedule``, ``step`` (one POET generation; a creation's split
                   in ``periodic`` and ``finish``) and its metrics
    records.py     host side: ``to_json`` (metrics.jsonl), ``lineage``, ``final_arrays``, ``progress``

Everything lives in one ``POETState`` pytree of **fixed capacity**: ``max_pairs`` (M) pair slots with
an ``active`` mask, and an ``Archive`` of ``archive_capacity`` (C) environments. Shapes never
change during a run, so every function compiles once.

Pair slots
    A slot holds an environment (``EnvParams``), an agent-population (``ga.Population``), its
    environment id, parent id and last score. Slots that were never used are *padding*: an
    environment with every presence flag False and a population of all-zero weights. Padding lanes
    are computed by the vmapped calls (fixed shapes) but never count as evaluations and never
    influence a result.

Environment ids, archive and lineage
    Environment ids are archive rows: the root (flat) environment is id 0, the n-th admitted child
    id n. ``state.archive`` holds the feature vector (C, 8) and the full ``EnvParams`` [C] of every
    environment ever admitted and its lineage (C,): parent id, generation admitted, generation
    removed (-1: still active / never), generation first solved (-1: never) and the score it was
    admitted with. If the archive ever fills up, no more children are admitted (the runner warns
    when ``archive_capacity`` is below the bound ``POETConfig.archive_bound()``).

Score
    ``score`` of a population in an environment = the best fresh ``eval_fn`` fitness (mean of
    ``ga.rollouts`` rollouts) among its ``score_top_k`` individuals ranked by stored fitness (default:
    the whole population). A pair's ``score`` field is refreshed at every transfer step (the score of
    the population the pair holds after the transfer; with a single pair the transfer step only
    scores it, which is how the root pair qualifies for reproduction) and set at admission (the
    child's score). The GA's own best survivor fitness is kept separately as ``train_best`` (it is
    a max over more, selected, noisy samples, so it is not used for the criteria).

One POET generation (``step``), with ``g`` = completed generations before the step:
    1. if ``g > 0`` and ``g % transfer_every == 0``: ``transfer``;
    2. if ``g > 0`` and ``g % create_every == 0``: ``create_environments`` (after the transfer, so
       the reproduction criterion uses fresh scores when ``create_every`` is a multiple of
       ``transfer_every``, as in the paper: 40 = 8 x 5);
    3. one GA generation for every active pair (``train_step``); ``g += 1``.
    This is docs/spec.md §5's 5-generation block (transfer; every 40: creation; 5 GA generations):
    block b starts at g = 5b, so transfers happen at g = 5, 10, ... and creations at g = 40, 80, ...
    (nothing happens before the first generation: there is one untrained pair, and the paper's code
    also starts by training). The root pair is the only pair until the first creation.

ANNECS (Wang et al. 2020, "accumulated number of novel environments created and solved"):
    the number of environments *admitted* by ``create_environments`` (so they passed the difficulty
    criterion when created; the root is not counted) whose pair later reached a score
    ``>= repro_threshold`` at some transfer step while the environment was active. Each environment
    counts once (``archive.solved`` holds the generation it was first solved); the count never
    decreases, also when the environment is later removed. ``state.archive.annecs`` is kept up to
    date and logged every generation.

Evaluation accounting (one evaluation = one individual's multi-rollout fitness = one ``eval_fn``
row): training adds 2P (ES: 2K + 1) per active pair per generation (``GenStats.evaluations``); a
transfer adds
``n_active**2 * score_k`` (plus, with proposal transfer, ``n_active**2 * (2P * proposal_generations +
score_k)``); a creation adds ``n_valid_children * n_active * score_k``. Children that are skipped
(no eligible parent, duplicates of the archive or of an earlier child) cost nothing: their
evaluation is skipped by ``lax.cond``. ``evaluations(state)`` is the sum of the three counters.
"""

from __future__ import annotations

# every name the single-module poetjax/poet.py of 0edc97f defined (its imported modules aside)
from poetjax.checks import is_int as _is_int, is_real as _is_real, is_traced as _is_traced
from poetjax.es import ESConfig
from poetjax.ga import EvalFn, GAConfig
from poetjax.jsonable import finite_or_none as _num
from poetjax.poet import archive
from poetjax.poet.archive import Archive
from poetjax.poet.config import BUDGET_MAX, POETConfig
from poetjax.poet.creation import (INT32_MAX, _admit, _admit_jit, _Children, _empty_create_info,
                                   _make_children, _make_children_jit, create_environments)
from poetjax.poet.generation import (_due, _summary, _summary_jit, _train_step_jit, capacity_for,
                                     finish, periodic, schedule, split, step, train_step,
                                     training_dispatch)
from poetjax.poet.records import _env_at, final_arrays, lineage, progress, to_json
from poetjax.poet.scoring import (CrossResult, _cross_score, _cross_score_jit, _train_generations,
                                  score)
from poetjax.poet.slots import (broadcast as _broadcast, pad_env, pad_population, put as _put,
                                take as _take, where as _where)
from poetjax.poet.state import POETState, _init, _init_jit, evaluations, init
from poetjax.poet.transfers import (_empty_transfer_info, _mark_solved, _transfer_apply,
                                    _transfer_apply_jit, transfer)
from poetjax.terrain import EnvParams

Config = POETConfig
name = "poet"

__all__ = [
    "Archive", "BUDGET_MAX", "Config", "CrossResult", "INT32_MAX", "POETConfig", "POETState",
    "archive", "create_environments", "evaluations", "final_arrays", "init", "lineage", "name",
    "capacity_for", "pad_env", "pad_population", "progress", "schedule", "score", "step", "to_json",
    "finish", "periodic", "split", "train_step", "training_dispatch",
    "transfer",
]
