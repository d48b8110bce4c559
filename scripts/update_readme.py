"""Rewrite the README's demo results from a `bivo demo` run: one command, no hand editing.

    python scripts/update_readme.py --demo runs/demo
    python scripts/update_readme.py --demo runs/s300 --section s300-results \
        --results docs/results-300.md --figure-out docs/figures/s300-frame.png --title "Results on 300 scenes"

Reads what the demo wrote (`demo.json`: Table I and the DriverSensor table, the rendered
frame; `evaluate/plan/plan_results.json`: Table II), copies the rendered figure to
`docs/figures/demo-frame.png`, writes `docs/demo-results.md` (the tables as the demo prints
them, the figure, and where they came from) and replaces the part of `README.md` between
`<!-- demo-results:start -->` and `<!-- demo-results:end -->` (`--section` names another
pair of markers, for a second run such as the 300-scene one) with the same figure and
tables. `make readme-figures` runs the demo (reusing its finished stages) and then this.
Exit status 2 with one line on stderr when an input is missing; nothing is written then.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from bivo.data.paths import write_text_atomic

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SECTION = "demo-results"
MAX_FIGURE_BYTES = 300 * 1024


class InputError(Exception):
    """A missing or unreadable input: reported as one line, exit status 2."""


def _load(path: Path) -> dict:
    if not path.is_file():
        raise InputError(f"{path}: not found (run bivo demo --out {path.parent} first)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err})") from None


def _git_commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (" (with uncommitted changes)" if dirty else "")


def _why(demo: Path, summary: dict, frame: int | None) -> str:
    """Why the demo would pick ``frame`` (bivo.evaluation.render.pick_frame), if it would."""
    from bivo.evaluation.render import pick_frame

    csv_path = Path(summary.get("plan_results", demo / "evaluate" / "plan")) / "plan_frames.csv"
    if frame is not None and csv_path.is_file():
        picked, why = pick_frame(csv_path)
        if picked == frame:
            return why
    return "chosen with --figure"


def tables(demo: Path) -> tuple[str, str, str, dict, dict]:
    """(Table I, DriverSensor table, Table II) as the demo prints them, the demo JSON and Table II's JSON."""
    from bivo.evaluation.driver_sensor import format_table as format_ds
    from bivo.evaluation.elbo import format_table as format_elbo
    from bivo.evaluation.protocol import format_seed_summary, seed_summary
    from bivo.evaluation.report import format_table as format_plan

    summary = _load(demo / "demo.json")
    for key in ("elbo", "driver_sensor"):
        if key not in summary:
            raise InputError(f"{demo / 'demo.json'}: no {key!r} (an older or unfinished demo run)")
    plan_dir = Path(summary.get("plan_results", demo / "evaluate" / "plan"))
    plan = _load(plan_dir / "plan_results.json")
    t2 = format_plan(plan) + "\n\n" + format_seed_summary(seed_summary(plan))
    return format_elbo(summary["elbo"]), format_ds(summary["driver_sensor"]), t2, summary, plan


def block(figure_rel: str, caption: str, t1: str, ds: str, t2: str, more: str) -> str:
    """The markdown of the figure and the three tables."""
    return "\n".join([
        f"![a critical frame of the demo, rendered by bivo render]({figure_rel})",
        "",
        f"*{caption}*",
        "",
        "Table I, the generators' bound on held-out occluded trajectories:",
        "",
        "```text", t1, "```",
        "",
        "The DriverSensor's fused map M_ego against the base rate and the raw observation:",
        "",
        "```text", ds, "```",
        "",
        "Table II, the planners' hindsight cost:",
        "",
        "```text", t2, "```",
        "",
        more,
    ])


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", type=Path, default=ROOT / "runs" / "demo", help="the bivo demo --out folder")
    p.add_argument("--figure", type=Path, help="figure to use instead of the demo's rendered frame")
    p.add_argument("--figure-frame", type=int, help="with --figure: the frame row it shows")
    p.add_argument("--figure-command", help="with --figure: the command that made it (recorded)")
    p.add_argument("--readme", type=Path, default=ROOT / "README.md")
    p.add_argument("--results", type=Path, default=ROOT / "docs" / "demo-results.md")
    p.add_argument("--figure-out", type=Path, default=ROOT / "docs" / "figures" / "demo-frame.png")
    p.add_argument("--section", default=DEFAULT_SECTION,
                   help="README markers <!-- SECTION:start --> ... <!-- SECTION:end --> to rewrite")
    p.add_argument("--title", default="Demo results", help="heading of the --results page")
    p.add_argument("--run-commit", help="the bivo commit the run was made with (default: this checkout's)")
    return p.parse_args(argv)


def markers(section: str) -> tuple[str, str]:
    """The README's start and end markers of `section`."""
    return f"<!-- {section}:start -->", f"<!-- {section}:end -->"


@dataclass
class DemoRun:
    """What a demo run wrote, read and checked: the tables, the JSONs, the figure, and the README's text."""

    t1: str
    ds: str
    t2: str
    summary: dict
    plan: dict
    render: dict  # path, frame, why and command of the figure
    figure: Path
    readme: str


def read_run(args: argparse.Namespace) -> DemoRun:
    """Every input, checked before anything is written; raises InputError."""
    start, end = markers(args.section)
    t1, ds, t2, summary, plan = tables(args.demo)
    render = summary.get("render") or {}
    if args.figure is not None:
        render = {"path": str(args.figure), "frame": args.figure_frame, "command": args.figure_command,
                  "why": _why(args.demo, summary, args.figure_frame)}
    figure = args.figure or (Path(render["path"]) if "path" in render else None)
    if figure is None or not figure.is_file():
        raise InputError(f"no rendered frame ({figure or args.demo / 'demo.json: render.path'}); rerun bivo demo "
                         "or pass --figure")
    if figure.stat().st_size > MAX_FIGURE_BYTES:
        raise InputError(f"{figure}: {figure.stat().st_size / 1024:.0f} KiB, over the README's "
                         f"{MAX_FIGURE_BYTES // 1024} KiB budget (render it with a lower --dpi)")
    readme = args.readme.read_text() if args.readme.is_file() else ""
    if readme.count(start) != 1 or readme.count(end) != 1 or readme.index(start) > readme.index(end):
        raise InputError(f"{args.readme}: needs one {start} ... {end} section")
    return DemoRun(t1, ds, t2, summary, plan, render, figure, readme)


def caption(render: dict) -> str:
    """The figure's caption: which frame, why, and what is drawn."""
    why = render.get("why") or "chosen with --figure"
    return (f"Frame {render.get('frame', '?')} of the demo's test split ({why}), in the ego frame at t: the "
            "space hidden from the ego shaded, M_ego over it, hidden agents (truth) dashed red; the legend names "
            "the samples and plans drawn, with each plan's hindsight cost.")


def provenance(args: argparse.Namespace, run: DemoRun) -> str:
    """Where the numbers come from: the run, this page's commit, the cache, the figure's command, the data."""
    plan, elbo = run.plan, run.summary["elbo"]
    counts = plan.get("counts", {})
    when = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    run_time = dt.datetime.fromtimestamp((args.demo / "demo.json").stat().st_mtime, dt.timezone.utc).strftime(
        "%Y-%m-%d %H:%M UTC")
    synth = args.demo / "nuscenes" / "bivo_synth.json"
    n_scenes = json.loads(synth.read_text()).get("scenes", "?") if synth.is_file() else "?"
    return "\n".join([
        f"- the demo run in `{args.demo}` (its demo.json written {run_time}"
        + (f", made with bivo commit {args.run_commit}" if args.run_commit else "")
        + f"); this page written {when} at bivo commit {_git_commit()} by `python scripts/update_readme.py --demo "
        f"{args.demo}" + (f" --figure {args.figure}" if args.figure else "")
        + "` (`make readme-figures` runs the demo, then this);",
        f"- cache {plan.get('cache')} (config hash {plan.get('config_hash')}); Table I over seeds "
        f"{elbo.get('seeds')}, {elbo.get('max_epochs')} epochs each; Table II on split {plan.get('split')}: "
        f"{counts.get('scenes')} scenes, {counts.get('open_loop_frames')} open-loop frames;",
        f"- the figure: `{run.render.get('command') or 'bivo render ...'}`;",
        f"- a synthetic dataset of {n_scenes} scenes and models trained on a CPU: these numbers "
        "show how the method does on bivo's synthetic test bed, not on nuScenes.",
    ])


def results_page(args: argparse.Namespace, run: DemoRun, text: str, where: str) -> str:
    """The --results page: title, provenance `where`, the figure (caption `text`), the tables, the other figures."""
    fig_rel_docs = os.path.relpath(args.figure_out, args.results.parent)
    summary = run.summary
    others = [str(f) for f in summary.get("elbo", {}).get("files", []) + summary.get("driver_sensor", {}).get(
        "files", []) if str(f).endswith(".png")] + list(run.plan.get("figures", []))
    return "\n".join([
        f"# {args.title}",
        "",
        "Generated by `scripts/update_readme.py` (for the demo's run: `make readme-figures`); do not edit by hand.",
        "",
        where,
        "",
        block(fig_rel_docs, text, run.t1, run.ds, run.t2, "Other figures of the run (under its --out folder): "
              + ", ".join(f"`{f}`" for f in others) + "." if others else ""),
        "",
    ])


def readme_with_section(args: argparse.Namespace, run: DemoRun, text: str) -> str:
    """The README with its section between the markers replaced by the figure (caption `text`) and the tables."""
    start, end = markers(args.section)
    fig_rel_readme = os.path.relpath(args.figure_out, args.readme.parent)
    res_rel = os.path.relpath(args.results, args.readme.parent)
    section = block(fig_rel_readme, text, run.t1, run.ds, run.t2,
                    f"Where these numbers come from, and the other figures: [{res_rel}]({res_rel}).")
    head, rest = run.readme.split(start)
    _, tail = rest.split(end)
    return f"{head}{start}\n{section}\n{end}{tail}"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        run = read_run(args)
    except InputError as err:
        print(f"update_readme: error: {err}", file=sys.stderr)
        return 2
    args.figure_out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run.figure, args.figure_out)  # before provenance: its commit says whether the checkout changed
    text = caption(run.render)
    write_text_atomic(args.results, results_page(args, run, text, provenance(args, run)))
    write_text_atomic(args.readme, readme_with_section(args, run, text))
    print(f"wrote {args.figure_out} ({args.figure_out.stat().st_size / 1024:.0f} KiB), {args.results}, and the "
          f"demo results section of {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
