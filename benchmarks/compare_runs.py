"""Paired comparison of two push-to-goal runs on the same episodes.

    python benchmarks/compare_runs.py results/push_to_goal.json results/exact_turn10.json \
        --names fast exact
    python benchmarks/compare_runs.py results/rl_bench.json results/rl_prior.json \
        --names "no prior" "policy prior" --predictor oracle svg --json results/prior_vs_none.json

``push_to_goal.py`` pairs the predictors of one run; runs that differ in a setting shared by
all predictors (``--mode``, ``--prior``, ``--planner``, ...) are two runs. This script pairs a
predictor's episodes across the two: for every (scenario/suite, predictor) in both it checks
the episodes are the same tasks (seed, patch, start and goal), then reports each run's success
rate (Wilson 95% CI), the exact McNemar test on the discordant episodes, and the mean final
position and yaw errors with a paired t-test. Episodes that are not the same task are refused
with a message naming the first difference. ``--pairs A_PRED=B_PRED`` pairs two different
predictors instead (run a's A_PRED against run b's B_PRED on the same tasks: an arm of a new run
against an arm of an older one, e.g. the shipped heads against heads trained since).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import ttest_rel

from benchmarks.stats import mcnemar, wilson_interval
from core.cli import UsageError, cli_main, option
from core.io import atomic_write, check_writable

PROG = "compare_runs"
TASK_KEYS = ("seed", "patch", "start", "goal")


@dataclass
class CompareConfig:
    """Two runs' JSON files (``push_to_goal.py --json``) and what to compare."""

    a: Path = option(help="first run's JSON", positional=True)
    b: Path = option(help="second run's JSON", positional=True)
    names: list[str] = option(
        default_factory=lambda: ["A", "B"], help="labels of the two runs", nargs=2
    )
    predictor: list[str] | None = option(
        None, help="predictors to compare (default: every one in both runs)", nargs="+"
    )
    pairs: list[str] | None = option(
        None,
        nargs="+",
        help="pair different predictors, A_PRED=B_PRED each (run a's A_PRED against run b's "
        "B_PRED on the same tasks, e.g. svg=head:runs/x/svg); replaces --predictor",
    )

    def pairings(self) -> list[tuple[str, str]] | None:
        """--pairs as (a's predictor, b's predictor); None: --predictor's or every one."""
        if self.pairs is None:
            return None if self.predictor is None else [(p, p) for p in self.predictor]
        out = []
        for item in self.pairs:
            pa, eq, pb = item.partition("=")
            if not eq or not pa or not pb:
                raise UsageError(f"--pairs {item!r}: write A_PRED=B_PRED")
            out.append((pa, pb))
        return out

    json: Path | None = option(None, help="write the comparison here")


def _load(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or "episodes" not in data:
        raise UsageError(f"{path}: not a push_to_goal.py --json file (no 'episodes')")
    return data


def _by_key(data: dict) -> dict[tuple[str, str], dict[int, dict]]:
    out: dict[tuple[str, str], dict[int, dict]] = {}
    for r in data["episodes"]:
        group = f"{r['scenario']}/{r['suite']}"
        out.setdefault((group, r["predictor"]), {})[r["episode"]] = r
    return out


def _same_task(ra: dict, rb: dict) -> str | None:
    for k in TASK_KEYS:
        va, vb = ra.get(k), rb.get(k)
        if isinstance(va, list) and isinstance(vb, list):
            if len(va) != len(vb) or not np.allclose(va, vb, atol=1e-9):
                return k
        elif va != vb:
            return k
    return None


def compare(a: dict, b: dict, pairs: list[tuple[str, str]] | None = None) -> list[dict]:
    """One row per (group, predictor) in both runs, or per (group, pair) of ``pairs`` (run a's
    predictor, run b's: ``CompareConfig.pairings``); raises UsageError when the episodes of a
    pair are not the same tasks."""
    ea, eb = _by_key(a), _by_key(b)
    if pairs is None:
        keys = [(g, p, p) for g, p in ea if (g, p) in eb]
    else:
        keys = [(g, pa, pb) for pa, pb in pairs for g, p in ea if p == pa and (g, pb) in eb]
        found = {(pa, pb) for _, pa, pb in keys}
        missing = [f"{pa}={pb}" if pa != pb else pa for pa, pb in pairs if (pa, pb) not in found]
        if missing:
            both = sorted({k[1] for k in ea if k in eb})
            flag = "--pairs" if any("=" in m for m in missing) else "--predictor"
            where = f"in both: {', '.join(both)}"
            if flag == "--pairs":
                where += f"; in a: {', '.join(sorted({k[1] for k in ea}))}; in b: "
                where += ", ".join(sorted({k[1] for k in eb}))
            raise UsageError(f"{flag} {' '.join(missing)}: not in both runs ({where})")
    if not keys:
        raise UsageError("the two runs share no (scenario/suite, predictor)")
    rows = []
    for group, pa, pb in keys:
        eps = sorted(set(ea[(group, pa)]) & set(eb[(group, pb)]))
        ra, rb = [ea[(group, pa)][e] for e in eps], [eb[(group, pb)][e] for e in eps]
        pred = pa if pa == pb else f"{pa} | {pb}"
        for x, y in zip(ra, rb, strict=True):
            diff = _same_task(x, y)
            if diff is not None:
                raise UsageError(
                    f"{group} {pred} episode {x['episode']}: the runs' {diff} differ "
                    f"({x.get(diff)!r} vs {y.get(diff)!r}); not the same task"
                )
        sa, sb = [bool(x["success"]) for x in ra], [bool(y["success"]) for y in rb]
        row = {"group": group, "predictor": pred, "a": pa, "b": pb, "n": len(eps)}
        for tag, s in (("a", sa), ("b", sb)):
            lo, hi = wilson_interval(sum(s), len(s))
            row[f"success_{tag}"], row[f"ci_{tag}"] = sum(s) / len(s), [lo, hi]
        row["mcnemar"] = mcnemar(sa, sb)
        errors = (("pos_err_cm", "pos_err_m", 100.0), ("yaw_err_deg", "yaw_err_deg", 1.0))
        for name, key, scale in errors:
            va = np.array([x[key] for x in ra]) * scale
            vb = np.array([y[key] for y in rb]) * scale
            p = float(ttest_rel(va, vb).pvalue) if len(eps) > 1 and np.any(va != vb) else 1.0
            row[name] = {"a": float(va.mean()), "b": float(vb.mean()), "p_value": p}
        rows.append(row)
    return rows


def print_table(rows: list[dict], names: list[str]) -> None:
    na, nb = names
    print(
        f"{'group':<26} {'predictor':<20} {'n':>3} {na + ' success':>20} {nb + ' success':>20} "
        f"{'A/B only':>9} {'p':>6} {'pos cm A/B (p)':>20} {'yaw deg A/B (p)':>20}"
    )
    for r in rows:
        m = r["mcnemar"]
        sa = f"{r['success_a']:.2f} [{r['ci_a'][0]:.2f}, {r['ci_a'][1]:.2f}]"
        sb = f"{r['success_b']:.2f} [{r['ci_b'][0]:.2f}, {r['ci_b'][1]:.2f}]"
        pe, ye = r["pos_err_cm"], r["yaw_err_deg"]
        pos = f"{pe['a']:.2f}/{pe['b']:.2f} ({pe['p_value']:.2f})"
        yaw = f"{ye['a']:.1f}/{ye['b']:.1f} ({ye['p_value']:.2f})"
        ab = f"{m['a_only']}/{m['b_only']}"
        print(
            f"{r['group']:<26} {r['predictor']:<20} {r['n']:>3} {sa:>20} {sb:>20} "
            f"{ab:>9} {m['p_value']:>6.3f} {pos:>20} {yaw:>20}"
        )


def run(cfg: CompareConfig) -> list[dict]:
    """Pair the two runs, print the table (and write ``--json``); returns the rows."""
    if cfg.json is not None:
        try:
            check_writable(cfg.json, "--json")
        except ValueError as e:
            raise UsageError(str(e)) from None
    a, b = _load(cfg.a), _load(cfg.b)
    rows = compare(a, b, cfg.pairings())
    print_table(rows, cfg.names)
    if cfg.json is not None:
        out = {
            "a": {"path": str(cfg.a), "name": cfg.names[0], "config": a.get("config")},
            "b": {"path": str(cfg.b), "name": cfg.names[1], "config": b.get("config")},
            "rows": rows,
        }
        with atomic_write(cfg.json) as f:
            json.dump(out, f, indent=1)
        print(f"wrote {cfg.json}")
    return rows


def main(argv: list[str] | None = None) -> int:
    return cli_main(CompareConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
