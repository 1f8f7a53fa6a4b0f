"""Grids of cells on Hydra's launchers: joblib on one machine (the default), submitit on SLURM.

A grid is a list of :class:`Cell`: a named command (a Python script and its arguments) with,
optionally, files to publish once it succeeds. ``launch(cells, folder, launcher, jobs)`` runs
them as one Hydra multirun of this module's job over the cells' indices::

    python -m frm_recipes.grid --multirun grid=<folder>/.grid/<id>/grid.json
        cell=range(0,n) hydra/launcher=joblib hydra.launcher.n_jobs=2

so the launcher decides where each cell runs: ``joblib`` in ``jobs`` worker processes of this
machine (no service to start), ``submitit_local`` through submitit's local executor (the job
files and pickling of SLURM, on this machine), ``submitit_slurm`` as a SLURM job array. Each job
runs its cell's command as a subprocess with its output in ``<folder>/<name>.log`` and leaves
``<folder>/<name>.state.json``: ``running`` (host and pid), ``done`` or ``failed`` with the
exit code and the log's last line. A failed cell does not stop the others.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

LAUNCHERS = ("joblib", "submitit_local", "submitit_slurm")
"""Hydra launcher plugins a grid runs on (``hydra/launcher=<name>``)."""
SHARED_MACHINE = ("joblib", "submitit_local")
"""Launchers whose cells share this machine's cores: one torch thread per cell by default."""
SUBMITIT_PLUGIN = "hydra_plugins.hydra_submitit_launcher"
"""The plugin of the ``submitit_*`` launchers, in the ``cluster`` extra."""
STATES = ("done", "running", "failed", "partial", "todo")
"""A cell's states in status order: ``partial`` has something to resume from, ``todo`` not."""


@dataclass(frozen=True)
class Cell:
    """One job of a grid.

    ``command``: a Python script's path and its arguments, run with this interpreter;
    ``publish``: ``(source folder, target folder, file names)``, the files copied once the
    command succeeds (those that exist); ``env``: extra environment variables.
    """

    name: str
    command: list[str]
    publish: tuple[str, str, list[str]] | None = None
    env: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"a cell's name must be a plain file name, got {self.name!r}")
        if not self.command:
            raise ValueError(f"cell {self.name!r} has no command")


def state_path(folder: Path, name: str) -> Path:
    """``<folder>/<name>.state.json``: what the cell's last job said of it."""
    return Path(folder) / f"{name}.state.json"


def log_path(folder: Path, name: str) -> Path:
    """``<folder>/<name>.log``: the output of the cell's command (appended by every job)."""
    return Path(folder) / f"{name}.log"


def default_threads(launcher: str, jobs: int) -> int | None:
    """Torch threads per cell: 1 when several cells share this machine, else torch's default."""
    return 1 if launcher in SHARED_MACHINE and jobs > 1 else None


def _write_state(folder: Path, name: str, state: dict) -> None:
    path = state_path(folder, name)
    temporary = path.with_suffix(".tmp")
    temporary.write_text(json.dumps(state, indent=1))
    temporary.replace(path)


def _lines(text: str) -> list[str]:
    """The non-empty lines of ``text`` without Hydra's hint of a full stack trace."""
    stripped = (line.strip() for line in text.splitlines())
    return [line for line in stripped if line and "HYDRA_FULL_ERROR" not in line]


def _last_line(path: Path) -> str:
    lines = _lines(path.read_text(errors="replace"))
    return lines[-1] if lines else "no output"


def run_cell(cell: Cell, folder: Path, threads: int | None = None) -> dict:
    """Run ``cell``'s command here, publish its files on success; returns its final state.

    ``threads``: ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` of the command (torch's CPU threads);
    None leaves them as they are.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **cell.env}
    if threads is not None:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    start = time.time()
    _write_state(
        folder,
        cell.name,
        {"state": "running", "host": socket.gethostname(), "pid": os.getpid(), "start": start},
    )
    print(f"start {cell.name}", flush=True)
    log = log_path(folder, cell.name)
    with log.open("a") as out:
        code = subprocess.run(
            [sys.executable, *cell.command], stdout=out, stderr=subprocess.STDOUT, env=env
        ).returncode
    state = {"state": "done" if code == 0 else "failed", "exit_code": code, "start": start}
    state["seconds"] = round(time.time() - start, 3)
    if code == 0 and cell.publish is not None:
        source, target, names = cell.publish
        Path(target).mkdir(parents=True, exist_ok=True)
        for name in names:
            if (Path(source) / name).is_file():
                shutil.copy2(Path(source) / name, Path(target) / name)
        state["published"] = str(target)
    if code != 0:
        state["error"] = _last_line(log)
        print(f"failed {cell.name} (exit {code}): {state['error']}; see {log}", flush=True)
    else:
        print(f"done {cell.name}" + (f" -> {cell.publish[1]}" if cell.publish else ""), flush=True)
    _write_state(folder, cell.name, state)
    return state


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def last_state(folder: Path, name: str) -> dict | None:
    """The cell's state file, or None (also for a ``running`` state whose process is gone).

    A process is known gone only on this host: a killed grid here leaves no running cell.
    """
    path = state_path(folder, name)
    if not path.is_file():
        return None
    state = json.loads(path.read_text())
    running_here = state["state"] == "running" and state.get("host") == socket.gethostname()
    if running_here and not _alive(state["pid"]):
        return None
    return state


def cell_state(folder: Path, name: str, own: str) -> tuple[str, str | None]:
    """The cell's status and its error (None unless ``failed``).

    ``own``: the grid's ``done`` / ``partial`` / ``todo``, read from the cell's outputs; it holds
    unless the cell is not done and its state file says it is running or its last job failed.
    """
    state = last_state(folder, name)
    if own != "done" and state is not None and state["state"] in ("running", "failed"):
        return state["state"], state.get("error")
    return own, None


def status_lines(states: Sequence[tuple[str, str, str | None]]) -> list[str]:
    """One line per state of :data:`STATES` from ``(name, state, error)``; failures with errors."""
    lines = []
    for state in STATES:
        named = [name if e is None else f"{name} ({e})" for name, s, e in states if s == state]
        separator = "; " if state == "failed" else " "
        lines.append(f"{state} ({len(named)}): {separator.join(named) or '-'}")
    return lines


def launcher_overrides(launcher: str, jobs: int) -> list[str]:
    """The Hydra overrides that run ``jobs`` cells at a time on ``launcher``."""
    if launcher not in LAUNCHERS:
        raise ValueError(f"launcher must be one of {LAUNCHERS}, got {launcher!r}")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if launcher != "joblib" and importlib.util.find_spec(SUBMITIT_PLUGIN) is None:
        raise ValueError(
            f"the {launcher} launcher needs the cluster extra: pip install -e '.[cluster]'"
        )
    if launcher == "joblib":
        return ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs}"]
    if launcher == "submitit_local":  # the local executor starts every job at once: batches
        return ["hydra/launcher=submitit_local", f"hydra.sweeper.max_batch_size={jobs}"]
    return ["hydra/launcher=submitit_slurm", f"hydra.launcher.array_parallelism={jobs}"]


def launch(
    cells: Sequence[Cell],
    folder: Path,
    *,
    launcher: str = "joblib",
    jobs: int = 1,
    threads: int | None | str = "auto",
    extra: Sequence[str] = (),
    echo: bool = True,
) -> dict[str, dict]:
    """Run ``cells`` through Hydra's ``launcher``, ``jobs`` at a time; returns each one's state.

    ``threads``: torch threads per cell (``"auto"``: :func:`default_threads`); ``extra``: more
    Hydra overrides (``hydra.launcher.partition=gpu``, ``hydra.launcher.timeout_min=600``);
    ``echo``: print each cell's start and end (the jobs' output; False: nothing). A
    cell whose job never ran (a launcher error) has the state ``failed`` with that error.
    """
    overrides = launcher_overrides(launcher, jobs)
    cells = list(cells)
    if not cells:
        return {}
    names = [cell.name for cell in cells]
    if len(set(names)) != len(names):
        raise ValueError(f"cell names repeat: {sorted({n for n in names if names.count(n) > 1})}")
    if threads == "auto":
        threads = default_threads(launcher, jobs)
    folder = Path(folder).resolve()
    run = folder / ".grid" / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    run.mkdir(parents=True)
    spec = {"folder": str(folder), "threads": threads, "cells": [asdict(c) for c in cells]}
    (run / "grid.json").write_text(json.dumps(spec, indent=1))
    for name in names:  # a state left from an earlier job is stale once the cell starts again
        state_path(folder, name).unlink(missing_ok=True)
    command = [
        sys.executable,
        "-m",
        "frm_recipes.grid",
        "--multirun",
        f"grid={run / 'grid.json'}",
        f"cell=range(0,{len(cells)})",
        f"hydra.sweep.dir={run / 'hydra'}",
        "hydra.output_subdir=null",
        "hydra/job_logging=disabled",
        "hydra/hydra_logging=disabled",
        *overrides,
        *extra,
    ]
    stdout = None if echo else subprocess.DEVNULL
    result = subprocess.run(command, stdout=stdout, stderr=subprocess.PIPE, text=True)
    error = None
    if result.returncode:
        sys.stderr.write(result.stderr)
        error = _launcher_error(result.stderr)
    states = {}
    for name in names:
        path = state_path(folder, name)
        state = json.loads(path.read_text()) if path.is_file() else None
        if state is None or state["state"] == "running":
            state = {"state": "failed", "error": error or "the job ended before its cell did"}
            _write_state(folder, name, state)
        states[name] = state
    return states


def _launcher_error(stderr: str) -> str:
    """Hydra's error in one line: its first two lines."""
    lines = _lines(stderr)
    return ": ".join(lines[:2]) if lines else "the launcher failed"


@dataclass
class GridJob:
    """The multirun job's config: the grid's ``grid.json`` and the index of the cell to run."""

    grid: str = "???"
    cell: int = "???"  # type: ignore[assignment]  # Hydra's missing value


def job(cfg) -> None:
    """The multirun's task: run cell ``cfg.cell`` of ``cfg.grid``.

    A module-level function of an importable module, so that launchers pickle it by reference.
    """
    spec = json.loads(Path(cfg.grid).read_text())
    cell = dict(spec["cells"][cfg.cell])
    publish = cell.pop("publish")
    run_cell(
        Cell(**cell, publish=None if publish is None else tuple(publish)),
        Path(spec["folder"]),
        spec["threads"],
    )


def main() -> None:
    """``python -m frm_recipes.grid --multirun grid=... cell=...``: Hydra's command line."""
    import hydra
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="grid_job", node=GridJob)
    hydra.main(config_path=None, config_name="grid_job", version_base="1.3")(job)()


if __name__ == "__main__":
    from frm_recipes.grid import main as grid_main  # the importable module, not __main__

    grid_main()
