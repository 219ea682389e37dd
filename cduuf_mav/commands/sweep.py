"""``cduuf sweep``: the grid of in-process simulations (scenarios x seeds x configuration values)
on local processes or a Dask cluster, resumable, with its tables and comparison figures."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from cduuf_mav.commands.options import PACKAGED_SCENARIOS, add_mission_time
from cduuf_mav.commands.skeleton import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    StopRequest,
    UsageError,
    add_log_level,
    make_parser,
    run_main,
)

DESCRIPTION = """Fly the grid scenarios x seeds x configuration values in-process (what cduuf sim
runs, without figures) and write one table of per-run figures and per-group statistics.

Every --set key=v1,v2 is one axis of the grid (values are TOML, as cduuf sim --set); a group is
one scenario with one combination of values. Runs execute on --jobs local processes (default:
the CPUs this process may use) or, with --cluster, on an existing Dask distributed scheduler
(pip install 'cduuf-mav[cluster]' on this host and every worker). Finished runs are kept in
DIR/runs/ and skipped when the sweep is run again (same scenario, seed and settings); Ctrl-C
stops every worker at once and writes the tables of what finished.

Writes DIR/runs.csv, DIR/groups.csv, DIR/sweep.md and DIR/figures/ (CDFs and box plots per
scenario). Example:

  cduuf sweep --scenario paper-sinusoid --seeds 0..23 --set controller=miqp,baseline --out runs/sweep"""


def _jobs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of processes: {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def default_jobs() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf sweep", DESCRIPTION)
    ap.add_argument("--scenario", dest="scenarios", action="append", required=True, metavar="SCENARIO",
                    help=f"a packaged scenario ({PACKAGED_SCENARIOS}) or a scenario .toml file (repeatable)")
    ap.add_argument("--seeds", required=True, metavar="SEEDS",
                    help="seeds of the UAV starts: A..B (inclusive), a list 0,3,7, or both (0..4,9)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=V1[,V2...]",
                    help="one controller configuration key and its values, one axis of the grid (repeatable)")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=_jobs, default=None, metavar="N",
                       help="local worker processes (default: the CPUs this process may use; 1: in this process)")
    where.add_argument("--cluster", default=None, metavar="ADDRESS",
                       help="run on the Dask distributed scheduler at ADDRESS (tcp://host:8786)")
    ap.add_argument("--out", type=Path, required=True, metavar="DIR", help="the sweep folder (created; reused to resume)")
    add_mission_time(ap)
    ap.add_argument("--no-progress", action="store_true", help="no progress bar or progress lines")
    ap.add_argument("--no-figures", action="store_true", help="do not draw the comparison figures")
    add_log_level(ap)
    return ap


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf sweep``; returns the exit status (0 every run finished, 1 a run
    failed, 2 bad options, 130 stopped by Ctrl-C or SIGTERM)."""
    return run_main("cduuf sweep", build_parser(), _run, argv)


class _Progress:
    """A tqdm bar on a terminal, else one line per finished run (nothing with ``--no-progress``)."""

    def __init__(self, total: int, done: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, done, enabled
        self.tty = enabled and bool(getattr(sys.stderr, "isatty", lambda: False)())
        self.bar: Any = None
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, desc="sweep", unit="run", file=sys.stderr, dynamic_ncols=True)

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        what = f"{row.get('group')} seed {row.get('seed')}" + (" FAILED" if "error" in row else "")
        if self.bar is not None:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(1)
        elif self.enabled:
            print(f"cduuf sweep: {self.done}/{self.total} {what}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run(args: argparse.Namespace, stop: StopRequest) -> int:
    import msgspec

    from cduuf_mav.config import load_config
    from cduuf_mav.scenario import ScenarioError, load_scenario
    from cduuf_mav.sweep import store
    from cduuf_mav.sweep.engines import ClusterError, run_dask, run_local
    from cduuf_mav.sweep.grid import GridError, build_grid, parse_seeds, parse_set_values

    try:
        seeds = parse_seeds(args.seeds)
        sets = parse_set_values(args.sets)
        scenarios = []
        for name in dict.fromkeys(args.scenarios):
            sc = load_scenario(name)
            if args.mission_time_s is not None:
                sc = msgspec.structs.replace(sc, duration_s=args.mission_time_s)
            scenarios.append(sc)
        specs = build_grid(scenarios, seeds, sets)
    except (GridError, ScenarioError) as exc:
        raise UsageError(str(exc)) from None
    out: Path = args.out
    try:
        (out / store.RUNS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the sweep folder {out}: {exc}") from None

    done = store.finished_rows(out, specs)
    todo = [s for s in specs if s.key not in done]
    by_key = {s.key: s for s in specs}
    print(f"cduuf sweep: {len(specs)} runs ({len(scenarios)} scenario(s) x {len(seeds)} seed(s) x "
          f"{len(specs) // max(1, len(scenarios) * len(seeds))} setting(s)); {len(done)} already finished in {out}, "
          f"{len(todo)} to run " + (f"on {args.cluster}" if args.cluster else f"on {_where(args.jobs, len(todo))}"),
          file=sys.stderr)
    failed: list[dict[str, Any]] = []
    progress = _Progress(len(specs), len(done), not args.no_progress)

    def on_result(row: dict[str, Any]) -> None:
        progress.update(row)
        if "error" in row:
            failed.append(row)
            print(f"cduuf sweep: run {row.get('group')} seed {row.get('seed')} failed:\n{row['error']}", file=sys.stderr)
            return
        done[row["key"]] = row
        store.save_row(out, by_key[row["key"]], row)

    t0 = time.perf_counter()
    try:
        if not todo:
            complete = True
        elif args.cluster:
            complete = run_dask(todo, args.cluster, stop, on_result)
        else:
            complete = run_local(todo, args.jobs or default_jobs(), stop, on_result)
    except ClusterError as exc:
        progress.close()
        print(f"cduuf sweep: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:  # a second Ctrl-C: the engine's finally blocks have stopped the workers
        complete = False
    finally:
        progress.close()
    wall = time.perf_counter() - t0
    rows = [done[s.key] for s in specs if s.key in done]
    d_min = load_config(overrides=specs[0].overrides()).d_min_m
    paths = _write_tables(out, rows, args, wall, complete)
    if rows and not args.no_figures:
        from cduuf_mav.sweep.figures import plot_sweep

        paths += plot_sweep(rows, out / "figures", d_min)
    from cduuf_mav.sweep.table import group_summary_markdown

    print(group_summary_markdown(rows), end="")
    print(f"cduuf sweep: {len(rows)}/{len(specs)} runs in the tables; {wall:.1f} s wall; wrote "
          + ", ".join(str(p.relative_to(out)) for p in paths) + f" in {out}", file=sys.stderr)
    if not complete:
        print(f"cduuf sweep: stopped; {len(specs) - len(rows)} runs not finished (run the same command to resume)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_FAILED if failed else EXIT_OK


def _where(jobs: int | None, todo: int) -> str:
    n = min(jobs or default_jobs(), max(todo, 1))
    return "this process" if n <= 1 else f"{n} local processes"


def _write_tables(out: Path, rows: list[dict[str, Any]], args: argparse.Namespace, wall_s: float,
                  complete: bool) -> list[Path]:
    from cduuf_mav.sweep import store
    from cduuf_mav.sweep.table import group_summary_markdown, group_table, run_table, to_csv, to_markdown

    rh, rc = run_table(rows)
    gh, gc = group_table(rows)
    cmd = "cduuf sweep " + " ".join(shlex.quote(a) for a in _argv(args))
    md = [f"# Sweep\n\nCommand: `{cmd}`\n",
          f"{len(rows)} runs in this table" + ("" if complete else " (the sweep was stopped before the end)") + ".\n",
          "## Per group\n", group_summary_markdown(rows), "\n### All group statistics\n", to_markdown(gh, gc),
          "\n## Per run\n", to_markdown(rh, rc)]
    return [store.write_text(out / "runs.csv", to_csv(rh, rc)), store.write_text(out / "groups.csv", to_csv(gh, gc)),
            store.write_text(out / "sweep.md", "\n".join(md))]


def _argv(args: argparse.Namespace) -> list[str]:
    """The options that decide the grid, as they would be typed (for the table's header)."""
    out: list[str] = []
    for sc in args.scenarios:
        out += ["--scenario", sc]
    out += ["--seeds", args.seeds]
    for s in args.sets:
        out += ["--set", s]
    if args.mission_time_s is not None:
        out += ["--mission-time", format(args.mission_time_s, "g")]
    out += ["--out", str(args.out)]
    return out
