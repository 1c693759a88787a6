"""A run's reading beyond its summary: does bootstrapping help on the same states, and where it does not, why.

From the records of a run directory (read-only, so a run in progress can be read): for every evaluated variant,
set and snapshot, the paired comparison with the baseline on the same evaluation states (both succeed, only the
baseline, only the bootstrapped library, neither; McNemar's exact test; for a variant with its own baseline, its
rule on the originals, also paired with that), how often a step transferred a derived
(bootstrapped) entry rather than an original and how those steps ended, and per training set the entries added.
`ttviz report RUN` prints it as Markdown.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scipy.stats import binomtest

from ttviz.engine.config import ReportConfig
from ttviz.engine.records import OUTCOMES, STEP_STATUSES
from ttviz.engine.rundir import RunDir, iter_records, slim, write_text_atomic
from ttviz.engine.summary import entries_added, wilson
from ttviz.errors import InvalidInputError


@dataclass(frozen=True)
class Paired:
    """Evaluation states attempted by both the baseline and one bootstrapped library, by who tied the knot."""

    both: int
    only_baseline: int
    only_variant: int
    neither: int

    @property
    def n(self) -> int:
        return self.both + self.only_baseline + self.only_variant + self.neither

    @property
    def difference(self) -> float:
        """Variant success rate minus baseline success rate on these states."""
        return (self.only_variant - self.only_baseline) / self.n if self.n else float("nan")

    @property
    def p_value(self) -> float:
        """McNemar's exact two-sided test: are the discordant states split evenly?"""
        discordant = self.only_baseline + self.only_variant
        return float(binomtest(self.only_variant, discordant).pvalue) if discordant else 1.0


@dataclass(frozen=True)
class StepOrigins:
    """Evaluation steps by the kind of entry transferred: original demonstrations or derived (bootstrapped) ones.
    statuses: per origin, how the step ended ("ok", "sim_fault", "invalid_transfer"); knots: steps that tied it."""

    steps: dict[str, int]
    statuses: dict[str, dict[str, int]]
    knots: dict[str, int]


@dataclass(frozen=True)
class StageTable:
    """Where attempts go wrong, by the rope's stage (`rope_stage`) and the chosen entry's, from the step records.

    steps: per "step k: <rope stage> rope, <entry stage> entry", how many steps and the stages they left the rope
    in. sequences: per sequence of chosen entries' stages, the attempts' outcomes. failures_first_wrong_stage: failed
    attempts by their first step whose entry's stage differs from the rope's ("none": every choice matched).
    Records written before stages were kept are left out (counted in `unstaged`)."""

    steps: dict[str, dict[str, Any]]
    sequences: dict[str, dict[str, int]]
    failures_first_wrong_stage: dict[str, int]
    unstaged: int

    def to_json(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "sequences": self.sequences,
            "failures_first_wrong_stage": self.failures_first_wrong_stage,
            "unstaged": self.unstaged,
        }


def stage_table(records: list[dict[str, Any]]) -> StageTable:
    """The `StageTable` of records in slim JSON form (or any dicts with "outcome" and "steps": [{"stages"}])."""
    steps: dict[str, Counter[str]] = {}
    sequences: dict[str, Counter[str]] = {}
    first_wrong: Counter[str] = Counter()
    unstaged = 0
    for r in records:
        stages = [s.get("stages") for s in r["steps"]]
        if not stages or any(st is None for st in stages):
            unstaged += 1
            continue
        for k, st in enumerate(stages):
            steps.setdefault(f"step {k}: {st['before']} rope, {st['chosen']} entry", Counter())[st["after"]] += 1
        sequences.setdefault(" ".join(st["chosen"] for st in stages), Counter())[r["outcome"]] += 1
        if r["outcome"] != "knot":
            wrong = next((k for k, st in enumerate(stages) if st["before"] != st["chosen"]), None)
            where = "none" if wrong is None else f"step {wrong}: {stages[wrong]['before']} rope, "
            first_wrong[where if wrong is None else where + f"{stages[wrong]['chosen']} entry"] += 1
    by_count = sorted(sequences.items(), key=lambda kv: (-sum(kv[1].values()), kv[0]))
    return StageTable(
        {k: {"n": sum(c.values()), "after": dict(c)} for k, c in sorted(steps.items())},
        {k: dict(c) for k, c in by_count},
        dict(first_wrong.most_common()),
        unstaged,
    )


@dataclass(frozen=True)
class GroupReading:
    """One evaluated library: a variant's set at a snapshot, or (set_index and snapshot None) a variant's own
    baseline. paired_own: paired with the variant's own baseline, when it has one and this is a snapshot."""

    variant: str
    set_index: int | None
    snapshot: int | None
    n: int
    successes: int
    outcomes: dict[str, int]
    paired: Paired
    origins: StepOrigins
    first_step_derived: tuple[int, int]  # (attempts whose first step used a derived entry, of them successes)
    stages: StageTable
    paired_own: Paired | None = None


@dataclass(frozen=True)
class TrainingReading:
    variant: str
    set_index: int
    attempts: int
    successes: int
    entries_added: int


@dataclass(frozen=True)
class RunReading:
    baseline_n: int
    baseline_successes: int
    baseline_outcomes: dict[str, int]
    baseline_stages: StageTable
    groups: tuple[GroupReading, ...]
    training: tuple[TrainingReading, ...]


def is_derived(entry_id: str) -> bool:
    """Derived entries are named after the attempt that made them ("train/.../a0012/s1"); originals are not."""
    return "/" in entry_id


def _origins(records: list[dict[str, Any]]) -> StepOrigins:
    steps: Counter[str] = Counter()
    knots: Counter[str] = Counter()
    statuses: dict[str, Counter[str]] = {"original": Counter(), "derived": Counter()}
    for r in records:
        for s in r["steps"]:
            origin = "derived" if is_derived(s["chosen"]) else "original"
            steps[origin] += 1
            statuses[origin][s["status"]] += 1
            knots[origin] += bool(s["knot"])
    return StepOrigins(
        {o: steps[o] for o in statuses},
        {o: {st: c[st] for st in STEP_STATUSES} for o, c in statuses.items()},
        {o: knots[o] for o in statuses},
    )


def _paired(baseline: dict[int, bool], variant: dict[int, bool]) -> Paired:
    common = sorted(baseline.keys() & variant.keys())
    pairs = Counter((baseline[i], variant[i]) for i in common)
    return Paired(pairs[True, True], pairs[True, False], pairs[False, True], pairs[False, False])


def read_run(records: list[dict[str, Any]]) -> RunReading:
    """The reading of a run's records (slim JSON form, any order, complete or not)."""
    baseline = [r for r in records if r["phase"] == "eval" and r["variant"] == "baseline"]
    base_success = {r["index"]: bool(r["success"]) for r in baseline}
    groups: dict[tuple[str, int | None, int | None], list[dict[str, Any]]] = {}
    training: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in records:
        if r["phase"] == "eval" and r["variant"] != "baseline":
            groups.setdefault((r["variant"], r["set"], r["snapshot"]), []).append(r)
        elif r["phase"] == "train":
            training.setdefault((r["variant"], r["set"]), []).append(r)
    own = {v: {r["index"]: bool(r["success"]) for r in recs} for (v, s, _), recs in groups.items() if s is None}
    readings = []

    # A variant's own baseline first, then its sets and snapshots.
    def order(key: tuple[str, int | None, int | None]) -> tuple[str, int, int]:
        return key[0], -1 if key[1] is None else key[1], -1 if key[2] is None else key[2]

    for (variant, set_index, snapshot), recs in sorted(groups.items(), key=lambda kv: order(kv[0])):
        success = {r["index"]: bool(r["success"]) for r in recs}
        first_derived = [r for r in recs if r["steps"] and is_derived(r["steps"][0]["chosen"])]
        readings.append(
            GroupReading(
                variant,
                set_index,
                snapshot,
                len(recs),
                sum(bool(r["success"]) for r in recs),
                dict(Counter(r["outcome"] for r in recs)),
                _paired(base_success, success),
                _origins(recs),
                (len(first_derived), sum(bool(r["success"]) for r in first_derived)),
                stage_table(recs),
                _paired(own[variant], success) if variant in own and set_index is not None else None,
            )
        )
    train = tuple(
        TrainingReading(
            variant,
            set_index,
            len(recs),
            sum(bool(r["success"]) for r in recs),
            sum(entries_added(r) for r in recs),
        )
        for (variant, set_index), recs in sorted(training.items())
    )
    return RunReading(
        len(baseline),
        sum(base_success.values()),
        dict(Counter(r["outcome"] for r in baseline)),
        stage_table(baseline),
        tuple(readings),
        train,
    )


def load_reading(run_dir: str | Path) -> RunReading:
    """Read `run_dir`'s results.jsonl without changing it (an interrupted last line is left out)."""
    run = RunDir(Path(run_dir).resolve())
    if not run.results.exists():
        raise InvalidInputError(f"run: {run.results} not found (expected a run directory of `ttviz run`)")
    return read_run([slim(obj) for _, obj in iter_records(run)])


def _pct(k: int, n: int) -> str:
    if n == 0:
        return "n/a"
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def _outcomes(counts: dict[str, int]) -> str:
    return ", ".join(f"{o} {counts.get(o, 0)}" for o in OUTCOMES)


def _set(g: GroupReading) -> str:
    return "originals" if g.set_index is None else str(g.set_index)


def _after(g: GroupReading) -> str:
    return "0" if g.snapshot is None else str(g.snapshot)


def to_markdown(reading: RunReading) -> str:
    """The reading as Markdown tables (rates with 95 % Wilson intervals)."""
    lines = [
        f"Baseline (original demonstrations only): {_pct(reading.baseline_successes, reading.baseline_n)} "
        f"of {reading.baseline_n} states; {_outcomes(reading.baseline_outcomes)}.",
        "",
        "| variant | set | after | success [95 %] | paired with baseline: both / only baseline / only boot / "
        "neither | difference | McNemar p | outcomes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for g in reading.groups:
        p = g.paired
        lines.append(
            f"| {g.variant} | {_set(g)} | {_after(g)} | {_pct(g.successes, g.n)} | {p.both} / {p.only_baseline}"
            f" / {p.only_variant} / {p.neither} | {100 * p.difference:+.1f} pts | {p.p_value:.3g} | "
            f"{_outcomes(g.outcomes)} |"
        )
    lines += [
        "",
        "| variant | set | after | steps on derived entries | their ends: ok / sim_fault / invalid | knots tied "
        "by derived / original steps | attempts starting on a derived entry: success |",
        "|---|---|---|---|---|---|---|",
    ]
    for g in reading.groups:
        o = g.origins
        total = o.steps["derived"] + o.steps["original"]
        d = o.statuses["derived"]
        share = f"{o.steps['derived']} of {total} ({100 * o.steps['derived'] / total:.0f} %)" if total else "0"
        lines.append(
            f"| {g.variant} | {_set(g)} | {_after(g)} | {share} | {d['ok']} / {d['sim_fault']} / "
            f"{d['invalid_transfer']} | {o.knots['derived']} / {o.knots['original']} | "
            f"{_pct(g.first_step_derived[1], g.first_step_derived[0])} of {g.first_step_derived[0]} |"
        )
    own = [g for g in reading.groups if g.paired_own is not None]
    if own:
        lines += [
            "",
            "Variants with a rule of their own on the originals (registration, grids or stages), paired with it: the "
            "gain of bootstrapping alone.",
            "",
            "| variant | set | after | paired with own baseline: both / only own baseline / only boot / neither | "
            "difference | McNemar p |",
            "|---|---|---|---|---|---|",
        ]
        for g in own:
            p = g.paired_own
            lines.append(
                f"| {g.variant} | {g.set_index} | {g.snapshot} | {p.both} / {p.only_baseline} / {p.only_variant} / "
                f"{p.neither} | {100 * p.difference:+.1f} pts | {p.p_value:.3g} |"
            )
    lines += [
        "",
        "Stages (the rope's and the chosen entry's, `rope_stage`): the commonest sequences of chosen entries' stages"
        " with their outcomes, and failed attempts by their first choice of an entry of another stage than the rope's.",
        "",
        "| library | sequences of chosen stages: outcomes | failures by first wrong-stage choice |",
        "|---|---|---|",
    ]
    tables = [("baseline", reading.baseline_stages)]
    tables += [(f"{g.variant} {_set(g)} after {_after(g)}", g.stages) for g in reading.groups]
    for name, t in tables:
        seqs = "; ".join(
            f"{seq or '(none)'}: " + ", ".join(f"{o} {n}" for o, n in ends.items())
            for seq, ends in list(t.sequences.items())[:4]
        )
        fails = "; ".join(f"{where} ({n})" for where, n in list(t.failures_first_wrong_stage.items())[:3])
        unstaged = f" ({t.unstaged} records without stages)" if t.unstaged else ""
        lines.append(f"| {name} | {seqs or 'n/a'}{unstaged} | {fails or 'n/a'} |")
    lines += ["", "| variant | set | training attempts | success [95 %] | entries added |", "|---|---|---|---|---|"]
    for t in reading.training:
        lines.append(
            f"| {t.variant} | {t.set_index} | {t.attempts} | {_pct(t.successes, t.attempts)} | {t.entries_added} |"
        )
    return "\n".join(lines) + "\n"


def main(config: ReportConfig) -> int:
    """`ttviz report`: print the reading of `config.run`, and write it to `config.out` if given."""
    text = to_markdown(load_reading(config.run))
    print(text, end="")
    if config.out is not None:
        write_text_atomic(Path(config.out), text)
    return 0
