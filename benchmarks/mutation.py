"""Mutation score of the core modules, each against its own tests (mutmut): JSON and a docs table.

A mutant is a one-token change of the code (a flipped comparison, a changed constant, a dropped
argument); the tests kill it when one of them fails. Each module runs in a scratch copy of the
tree (the tracked files; the tree itself is never touched) with mutmut (pinned in the test
extra), against the test files that mirror it. Mutants of the functions a row does not cover are
not run. Score = killed / (all - equivalent); an equivalent mutant (one that cannot change any
behaviour) is excluded only when ``benchmarks/mutation_equivalents.toml`` names it with its
reason. Not in CI: the whole table took 85 min on the 2-core Intel VM (report claims: 52).

    python benchmarks/mutation.py [--modules pgd objectives ...] [--jobs 2]
        [--out results/benchmarks/mutation.json] [--docs docs/testing.md] [--keep DIR]

``--docs`` rewrites the table between the ``<!-- mutation table -->`` markers of that page;
``--survivors`` prints the diff of every surviving mutant (what the next test should catch).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
EQUIVALENTS = ROOT / "benchmarks" / "mutation_equivalents.toml"
MARKER = "<!-- mutation table -->"
KILLED = {1, 3}  # pytest failed (3: an internal error, which is a kill too)
SURVIVED = {0}
ALSO_COPY = ["recipes/", "torchrl_frm/", "frm_recipes/", "results/study/cat_seed1/"]
"""Copied beside the mutated sources (mutmut copies those and tests/ only): the recipes' configs
and scripts (``frm_recipes.config`` reads ``recipes/``), the packages a row does not mutate, and
the record a recipe test compares with."""


@dataclass(frozen=True)
class Row:
    """One line of the table: files to mutate, the tests that mirror them, a target score.

    ``functions``: fnmatch patterns of the functions whose mutants run (mutmut's mangled names,
    e.g. ``x_claims``, ``xǁRunRecordǁ*``); empty: every function of the files.
    """

    files: tuple[str, ...]
    tests: tuple[str, ...]
    target: float
    functions: tuple[str, ...] = ()


ROWS = {
    "pgd": Row(("torchrl_frm/pgd.py",), ("tests/test_pgd.py",), 0.85),
    "objectives": Row(
        (
            "torchrl_frm/objectives/_frm.py",
            "torchrl_frm/objectives/td3.py",
            "torchrl_frm/objectives/sac.py",
        ),
        ("tests/objectives",),
        0.85,
    ),
    "metrics": Row(("torchrl_frm/metrics.py",), ("tests/test_metrics.py",), 0.85),
    "attacks": Row(
        (
            "torchrl_frm/attacks/probe.py",
            "torchrl_frm/attacks/gradient.py",
            "torchrl_frm/attacks/policy.py",
            "torchrl_frm/attacks/search.py",
            "torchrl_frm/attacks/learned.py",
        ),
        ("tests/attacks", "tests/test_metrics.py"),
        0.85,
    ),
    "adversary": Row(("torchrl_frm/envs/adversary.py",), ("tests/envs/test_adversary.py",), 0.75),
    "evaluation": Row(
        ("torchrl_frm/envs/evaluation.py",), ("tests/envs/test_evaluation.py",), 0.75
    ),
    "report claims": Row(
        ("frm_recipes/report/claims.py", "frm_recipes/report/statistics.py"),
        ("tests/frm_recipes/test_report.py",),
        0.75,
    ),
    "checkpoint/resume": Row(
        ("frm_recipes/runs.py",),
        ("tests/frm_recipes/test_runs.py",),
        0.75,
        (
            "x_rng_state",
            "x_restore_rng_state",
            "x__byte_tensor",
            "x_save_checkpoint",
            "x_save_training_state",
            "x_load_training_state",
            "xǁRunRecordǁ*",
        ),
    ),
}


def equivalents() -> dict[str, str]:
    """``{mutant name: reason}`` from ``mutation_equivalents.toml``."""
    if not EQUIVALENTS.exists():
        return {}
    data = tomllib.loads(EQUIVALENTS.read_text())
    return {entry["mutant"]: entry["reason"] for entry in data.get("equivalent", [])}


def scratch_copy(target: Path) -> None:
    """The tracked files of the tree, copied to ``target``."""
    files = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout.split()
    for name in files:
        source = ROOT / name
        if source.is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)


def configure(tree: Path, row: Row) -> None:
    """The mutmut settings of ``row``, appended to the scratch copy's ``pyproject.toml``."""
    sources = sorted({name.split("/")[0] + "/" for name in row.files})
    lines = [
        "",
        "[tool.mutmut]",
        f"source_paths = {json.dumps(sources)}",
        f"only_mutate = {json.dumps(list(row.files))}",
        f"also_copy = {json.dumps([path for path in ALSO_COPY if path not in sources])}",
        f"pytest_add_cli_args_test_selection = {json.dumps(list(row.tests))}",
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-m", "not slow"]',
        "",
    ]
    with (tree / "pyproject.toml").open("a") as handle:
        handle.write("\n".join(lines))


def mutant_names(tree: Path, row: Row) -> dict[str, int | None]:
    """``{mutant: exit code}`` of the row's files, after a run (None: not run)."""
    out = {}
    for name in row.files:
        meta = tree / "mutants" / f"{name}.meta"
        if meta.exists():
            out.update(json.loads(meta.read_text())["exit_code_by_key"])
    return out


def keep(name: str, row: Row) -> bool:
    """Whether mutant ``name`` (``module.function__mutmut_k``) belongs to the row."""
    if not row.functions:
        return True
    function = name.rsplit(".", 1)[-1].partition("__mutmut_")[0]
    return any(fnmatch.fnmatchcase(function, pattern) for pattern in row.functions)


def mutmut(tree: Path, args: list[str], log) -> None:
    """Run ``mutmut <args>`` in ``tree`` (one torch thread: forked children share no pool)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": ""}
    command = [sys.executable, "-m", "mutmut", *args]
    subprocess.run(command, cwd=tree, env=env, check=True, stdout=log, stderr=subprocess.STDOUT)


def measure(
    label: str, row: Row, jobs: int, known: dict[str, str], keep_dir: Path | None, diffs: bool
) -> tuple[dict, dict[str, str]]:
    """Run one row: ``(summary, {survivor: its diff})`` (diffs only when ``diffs``)."""
    with tempfile.TemporaryDirectory(prefix="mutation-") as scratch:
        tree = Path(scratch)
        scratch_copy(tree)
        configure(tree, row)
        start = time.perf_counter()
        modules = [name.removesuffix(".py").replace("/", ".") for name in row.files]
        patterns = [f"{m}.{f}__mutmut_*" for m in modules for f in row.functions]
        try:
            with (tree / "mutmut.log").open("w") as log:
                mutmut(tree, ["run", "--max-children", str(jobs), *patterns], log)
        except subprocess.CalledProcessError:
            tail = (tree / "mutmut.log").read_text()[-3000:]
            message = f"error: mutmut failed on {label}; the end of its log:\n{tail}"
            raise SystemExit(message) from None
        seconds = time.perf_counter() - start
        codes = {n: c for n, c in mutant_names(tree, row).items() if keep(n, row)}
        counts = tally(codes, known)
        survivors = {}
        for name in counts["survivors"] if diffs else []:
            shown = subprocess.run(
                [sys.executable, "-m", "mutmut", "show", name],
                cwd=tree,
                capture_output=True,
                text=True,
                env={**os.environ, "PYTHONPATH": ""},
            )
            survivors[name] = "\n".join(
                line
                for line in shown.stdout.splitlines()
                if line[:1] in "+-" and line[:3] not in ("+++", "---")
            )
        if keep_dir is not None:
            shutil.copytree(tree / "mutants", keep_dir / label.replace(" ", "_"))
    summary = {
        "files": list(row.files),
        "tests": list(row.tests),
        **counts,
        "target": row.target,
        "met": bool(counts["score"] >= row.target),
        "seconds": round(seconds, 1),
    }
    return summary, survivors


def tally(codes: dict[str, int | None], known: dict[str, str]) -> dict:
    """A row's counts from ``{mutant: pytest exit code}`` and the named equivalents.

    Score = killed / (all - equivalent). A mutant named equivalent that a test kills is not
    equivalent: it counts as killed and is listed (and warned of) so the file gets fixed.
    """
    killed = sum(code in KILLED for code in codes.values())
    contradicted = sorted(n for n, c in codes.items() if n in known and c in KILLED)
    for name in contradicted:
        print(f"warning: {name} is listed as equivalent but a test kills it", file=sys.stderr)
    equivalent = sum(name in known and code not in KILLED for name, code in codes.items())
    survivors = sorted(n for n, c in codes.items() if c in SURVIVED and n not in known)
    counted = len(codes) - equivalent
    score = killed / counted if counted else float("nan")
    return {
        "mutants": len(codes),
        "killed": killed,
        "survived": len(survivors),
        "equivalent": equivalent,
        "other": len(codes) - killed - equivalent - len(survivors),  # timeouts, no tests
        "score": round(score, 4),
        "survivors": survivors,
        "killed_but_listed_equivalent": contradicted,
    }


def table(rows: dict[str, dict]) -> list[str]:
    """The docs table of a report's rows."""
    lines = [
        "| module | tests | mutants | killed | survived | equivalent | other | score | target |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in rows.items():
        tests = ", ".join(f"`{t}`" for t in r["tests"])
        mark = "met" if r["met"] else "missed"
        lines.append(
            f"| {label} | {tests} | {r['mutants']} | {r['killed']} | {r['survived']} | "
            f"{r['equivalent']} | {r['other']} | {r['score']:.1%} | {r['target']:.0%} ({mark}) |"
        )
    return lines


def write_docs(page: Path, report: dict) -> None:
    """Replace the table between the page's two markers."""
    text = page.read_text()
    if text.count(MARKER) != 2:
        raise SystemExit(f"error: {page} needs two '{MARKER}' lines around the table")
    head, _, rest = text.partition(MARKER)
    _, _, tail = rest.partition(MARKER)
    body = [
        f"Measured on {report['machine']} with mutmut {report['mutmut']}, "
        f"{report['jobs']} worker{'s' if report['jobs'] != 1 else ''}, "
        f"{report['seconds'] / 60:.0f} min in all (rows: {', '.join(report['rows'])}):",
        "",
        *table(report["rows"]),
    ]
    page.write_text(head + MARKER + "\n" + "\n".join(body) + "\n" + MARKER + tail)


def main(argv: list[str] | None = None) -> dict:
    """Measure the rows asked for and print the JSON (also returned)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modules", nargs="+", default=list(ROWS), metavar="ROW")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    parser.add_argument("--docs", type=Path, help="rewrite this page's mutation table")
    parser.add_argument("--keep", type=Path, help="copy each row's mutants/ folder here")
    parser.add_argument("--survivors", action="store_true", help="print survivors' diffs")
    args = parser.parse_args(argv)
    unknown = [m for m in args.modules if m not in ROWS]
    if unknown:
        parser.error(f"--modules must be among {list(ROWS)}, got {unknown}")
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    import mutmut as tool

    known = equivalents()
    start = time.perf_counter()
    rows, survivors = {}, {}
    for label in args.modules:
        rows[label], survivors[label] = measure(
            label, ROWS[label], args.jobs, known, args.keep, args.survivors
        )
        print(
            f"{label}: {rows[label]['score']:.1%} ({rows[label]['seconds']:.0f} s)", file=sys.stderr
        )
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "mutmut": tool.__version__,
        "jobs": args.jobs,
        "seconds": round(time.perf_counter() - start, 1),
        "rows": rows,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.survivors:
        for label, diffs in survivors.items():
            for name, diff in diffs.items():
                print(f"\n# {label}: {name}\n{diff}", file=sys.stderr)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.docs is not None:
        write_docs(args.docs, report)
    return report


if __name__ == "__main__":
    main()
