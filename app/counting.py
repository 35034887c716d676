"""The drum's counting experiment: success per method and strike count (issue "hit the drum
N times"), as `diffcontrol reproduce` runs it.

Each count N = 1..5 is 25 trials of `diffcontrol eval --task drum --count N` (the protocol's
evaluation seeds, the instruction drawn from N's training paraphrases), and the same again
with `--held-out` (N's phrasings no demonstration uses). N = 3 with the training phrasings is
Table II's drum column itself (`eval --task drum`: the same seeds, the same instructions), so
it is not run twice.

    kind           request                       results key
    count_1        eval --count 1                drum_count1
    ...            (count_3 is Table II's "drum")
    held_out_1     eval --count 1 --held-out     drum_held_out1
    ...

What happened in each trial is read from its final hit count: exactly N hits and rested
(success), N hits without coming to rest before the time limit, an extra hit (N + 1 ends the
episode), or fewer than N (stopped early; "no hit" if none at all).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from scenes.drum_instructions import COUNTS, DEFAULT_COUNT

#: reproduce's experiment kinds of the counting experiment -> (count, held-out phrasings).
KINDS: dict[str, tuple[int, bool]] = {
    **{f"count_{n}": (n, False) for n in COUNTS if n != DEFAULT_COUNT},
    **{f"held_out_{n}": (n, True) for n in COUNTS},
}


def experiments() -> dict[str, tuple[dict, str, str]]:
    """reproduce's `EXPERIMENTS` rows: kind -> (request switches, trials setting, results key)."""
    out = {}
    for kind, (n, held_out) in KINDS.items():
        switches = {"count": n, "held_out": True} if held_out else {"count": n}
        setting = "held_out_trials" if held_out else "count_trials"
        key = f"{{task}}_held_out{n}" if held_out else f"{{task}}_count{n}"
        out[kind] = (switches, setting, key)
    return out


def result_key(task: str, n: int, held_out: bool) -> str:
    """Where the count's metrics are in a method's results row (N = 3 trained: Table II's)."""
    if held_out:
        return f"{task}_held_out{n}"
    return task if n == DEFAULT_COUNT else f"{task}_count{n}"


def outcomes(metrics: Mapping, n: int) -> dict[str, int]:
    """What happened over one evaluation of count n: success, n hits but not rested, an
    extra hit, stopped early (fewer than n hits), of which no hit at all."""
    hits = [int(p.get("hits", 0)) for p in metrics["final_progress"]]
    success = round(metrics["success_rate"] * metrics["trials"])
    exact = sum(h == n for h in hits)
    return {
        "success": success,
        "not_rested": exact - success,
        "extra_hit": sum(h > n for h in hits),
        "stopped_early": sum(h < n for h in hits),
        "no_hit": sum(h == 0 for h in hits),
        "trials": len(hits),
    }


def summary(rows: Mapping[str, Mapping], task: str = "drum") -> dict[str, dict]:
    """method -> {"trained": {n: rate}, "held_out": {n: rate}, "mean_trained", "mean_held_out",
    "outcomes": {"trained"|"held_out": {n: outcomes}}} for the methods with count results."""
    out: dict[str, dict] = {}
    for m, row in rows.items():
        entry: dict = {"trained": {}, "held_out": {}, "outcomes": {"trained": {}, "held_out": {}}}
        for held_out, name in ((False, "trained"), (True, "held_out")):
            for n in COUNTS:
                key = result_key(task, n, held_out)
                if key in row:
                    entry[name][n] = row[key]["success_rate"]
                    entry["outcomes"][name][n] = outcomes(row[key], n)
        own = {result_key(task, n, h) for n in COUNTS for h in (False, True)} - {task}
        if not own & set(row):
            continue  # only Table II's drum column: no counting experiment for this method
        for name in ("trained", "held_out"):
            rates = entry[name]
            entry[f"mean_{name}"] = (
                sum(rates.values()) / len(rates) if len(rates) == len(COUNTS) else None
            )
        out[m] = entry
    return out


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


def render_table(results: Mapping, labels: Mapping[str, str]) -> str:
    """The counting table as markdown: success per method and count, trained and held-out
    phrasings, then what happened per count; '' if no method has count results."""
    counts = summary(results["results"])
    if not counts:
        return ""
    methods = [m for m in results["settings"]["methods"] if m in counts]
    head = ["Method", *(f"N = {n}" for n in COUNTS), "mean", *(f"held-out N = {n}" for n in COUNTS)]
    head.append("held-out mean")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        c = counts[m]
        cells = [labels[m]]
        cells += [_pct(c["trained"].get(n)) for n in COUNTS] + [f"**{_pct(c['mean_trained'])}**"]
        cells += [_pct(c["held_out"].get(n)) for n in COUNTS] + [_pct(c["mean_held_out"])]
        lines.append("| " + " | ".join(cells) + " |")
    for kind, title in (("trained", "training phrasings"), ("held_out", "held-out phrasings")):
        lines += [
            "",
            f"What happened, {title} (ok: exactly N hits and rested; not rested: N hits, no "
            "rest before the time limit; extra: hit N + 1; early: fewer than N hits, of which "
            "none at all):",
            "",
            "| Method | " + " | ".join(f"N = {n}" for n in COUNTS) + " |",
            "|---|" + "---|" * len(COUNTS),
        ]
        for m in methods:
            cells = [labels[m]]
            cells += [_outcome_cell(counts[m]["outcomes"][kind].get(n)) for n in COUNTS]
            lines.append("| " + " | ".join(cells) + " |")
    s = results["settings"]
    lines += [
        "",
        f"{s.get('count_trials', '?')} trials per count with the training phrasings and "
        f"{s.get('held_out_trials', '?')} with the held-out ones, the evaluation seeds of "
        "Table II; N = 3 with the training phrasings is Table II's drum column. Success: "
        "exactly N hits, then the stick at rest for 2.5 s; hit N + 1 ends the trial.",
    ]
    return "\n".join(lines) + "\n"


def _outcome_cell(o: Mapping[str, int] | None) -> str:
    """The non-zero outcomes of one evaluation, as "20 ok, 3 early (1 no hit), 2 extra"."""
    if o is None:
        return "—"
    parts = [
        f"{o[key]} {word}"
        for key, word in (("success", "ok"), ("not_rested", "not rested"), ("extra_hit", "extra"))
        if o[key]
    ]
    if o["stopped_early"]:
        none = f" ({o['no_hit']} no hit)" if o["no_hit"] else ""
        parts.append(f"{o['stopped_early']} early{none}")
    return ", ".join(parts)


def figure_data(results: Mapping) -> dict[str, dict[str, dict[int, float]]]:
    """method -> {"trained": {n: rate}, "held_out": {n: rate}} for `figures.count_figure`."""
    return {
        m: {"trained": c["trained"], "held_out": c["held_out"]}
        for m, c in summary(results["results"]).items()
    }


def methods_in(results: Mapping) -> Sequence[str]:
    counts = summary(results["results"])
    return [m for m in results["settings"]["methods"] if m in counts]
