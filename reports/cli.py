"""``semmap report``: ``semmap report INPUT… --out DIR`` (short for ``report build``) and ``semmap report paper``."""

from __future__ import annotations

import click

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import detector_kind_option, path_option, realdata_option, weights_option

__all__ = ["build_cmd", "paper_cmd", "report"]


class ReportGroup(click.Group):
    """A group whose first argument, when it names no sub-command, starts ``build``: so
    ``semmap report RUN… --out DIR`` works as well as ``semmap report build RUN… --out DIR``."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ("-h", "--help"):
            args = ["build", *args]
        return super().parse_args(ctx, args)


def _echo_err(msg: str) -> None:
    click.echo(msg, err=True)


@click.group("report", cls=ReportGroup, context_settings=CONTEXT)
def report() -> None:
    """Experiment reports: the paper's tables and figures from semmap's own runs, benchmarks and evaluations.

    'semmap report INPUT... --out DIR' is short for 'semmap report build INPUT... --out DIR'.

    \b
    Examples:
      semmap report runs/replay/lab runs/replay/lab_no_mgp bench_repair.json --out report/
      semmap report paper --out paper_report/ --quick
    """


@report.command("build", context_settings=CONTEXT)
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True))
@path_option("--out", "Report folder (report.html, report.md, figures/).", kind="dir", dest="out_dir", required=True)
@click.option("--title", default=None, help="Report title.")
@realdata_option("Real-data folder for the before/after depth pictures (default: $SEMMAP_REALDATA, then ../shared/realdata).")
@click.option(
    "--force",
    is_flag=True,
    help="Write into --out even when it holds files semmap did not write (only the report's own files are replaced).",
)
def build_cmd(inputs: tuple[str, ...], out_dir: str, title: str | None, realdata: str | None, force: bool) -> None:
    """Write report.html (self-contained), report.md and figures/*.png from runs, benchmarks and evaluations.

    INPUT is a replay run folder, a training run folder, a 'semmap report paper' folder, or a JSON file
    written by 'semmap bench ...' or 'semmap eval repair|detect'. Sections appear when their inputs do:
    depth repair, detection, MGP, semantic map, timing, comparison of runs, environment.

    \b
    Examples:
      semmap report runs/replay/lab --out report/
      semmap report build runs/replay/lab runs/replay/lab_no_mgp runs/train/sim eval_detect.json bench_detect.json --out report/
    """
    from reports.build import build_report

    res = build_report(inputs, out_dir, title, realdata, progress=_echo_err, force=force)
    click.echo(
        f"wrote {res.html} and {res.markdown} ({len(res.sections)} sections, {res.tables} tables, "
        f"{len(res.figures)} figures in {res.out / 'figures'}, {res.sources} sources) in {res.seconds:.1f} s"
    )
    for n in res.notes:
        click.echo(f"  note: {n}")


@report.command("paper", context_settings=CONTEXT)
@path_option("--out", "Folder for the work and the report.", kind="dir", dest="out_dir", required=True)
@click.option("--quick", is_flag=True, help="CI-sized: small sessions, dataset and benchmark times (a few minutes on 2 cores).")
@weights_option("Detector checkpoint (default: the bundled model when this checkout has it).")
@detector_kind_option(
    ("auto", "model", "truth"),
    "auto",
    "auto: the model when weights are found, else the ground-truth oracle (the report says so); model: fail without weights.",
)
@click.option(
    "--detect-every",
    type=click.IntRange(min=1),
    default=None,
    help="Detect every N frames (default: 1 with the model, 3 with the oracle, which never misses).",
)
@click.option(
    "--force",
    is_flag=True,
    help="Redo every step instead of reusing the finished ones in --out (and write into an --out that holds files semmap did not write).",
)
def paper_cmd(out_dir: str, quick: bool, weights: str | None, detector_kind: str, detect_every: int | None, force: bool) -> None:
    """Run the paper's experiments on the embedded data and write their report.

    Simulates the sessions and a labelled dataset, benchmarks and evaluates the depth repair (real
    frames in $SEMMAP_REALDATA) and the detector, replays every session with and without MGP, then
    builds the report in --out. Finished steps are reused when the command is run again.

    \b
    Examples:
      semmap report paper --out paper_report/ --quick
      semmap report paper --out paper_report/ --weights runs/train/sim/best.pt
    """
    from reports.paper import run_paper

    res = run_paper(
        out_dir, quick=quick, weights=weights, detector=detector_kind, detect_every=detect_every, force=force, progress=_echo_err
    )
    click.echo(
        f"reproduction finished in {res.seconds:.1f} s ({res.reused} of {res.steps} steps reused); detector: {res.detector}"
    )
    click.echo(
        f"wrote {res.report.html} and {res.report.markdown} ({res.report.tables} tables, {len(res.report.figures)} figures)"
    )
