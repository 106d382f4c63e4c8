"""The `twin` command: a thin layer over the library (run, cohort, bench, view, sweep, report)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print a table and write JSON naming the machine.")
app.add_typer(bench_app, name="bench")


def _fail(message: str, code: int) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


@app.command()
def run(
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Run folder (default runs/NAME-TIME).")] = None,
    duration: Annotated[Optional[float], typer.Option("--duration", help="Override scenario.duration_s, s.")] = None,
    rerun: Annotated[str, typer.Option("--rerun", help="save | spawn | connect | none")] = "save",
    save_obs: Annotated[bool, typer.Option("--save-obs", help="Also write the sensors' observations to obs/*.npz.")] = False,
    serial: Annotated[bool, typer.Option("--serial", help="Everything on one thread (scenario.parallel = false); "
                                         "the same results bit for bit.")] = False,
) -> None:
    """Simulate a scenario; write gt.npz (gt.zarr for a long run), metrics.json, recording.rrd and status into the run folder."""
    from twin.config import ScenarioError, load_scenario
    from twin.phantom import SimulationError
    from twin.run import PipelineError, default_out_dir, run_scenario

    if rerun not in ("save", "spawn", "connect", "none"):
        _fail(f"--rerun {rerun!r}: allowed save, spawn, connect, none", 2)
    overrides = {"scenario.duration_s": duration} if duration is not None else {}
    if serial:  # written into the run folder's scenario.toml like any other key
        overrides["scenario.parallel"] = False
    try:
        sc = load_scenario(scenario, overrides or None)
    except ScenarioError as error:
        _fail(str(error), 2)
    out_dir = out or default_out_dir(sc)
    try:
        # progress: a bar on a terminal, else a line every 10 s on stderr (twin.run.sensors.sample)
        result = run_scenario(sc, out_dir, rerun=rerun, progress=True, save_obs=save_obs)
    except ScenarioError as error:  # the run's own checks come before its folder (twin.run.runner)
        _fail(f"{error} (run folder {out_dir}, status written)" if out_dir.exists() else str(error), 2)
    except SimulationError as error:
        _fail(f"{error} (run folder {out_dir}, status written)", 1)
    except PipelineError as error:
        _fail(f"{error} (run folder {out_dir}: the other results and metrics.json are kept)", 1)
    g, r = result.metrics["gt"], result.metrics["run"]
    typer.echo(
        f"{sc.scenario.name}: {r['duration_s']:.1f} s simulated in {r['wall_s']:.1f} s "
        f"({r['realtime_factor']:.2f}x real time); tumor SI {g['tumor_si_mm']:.1f} AP {g['tumor_ap_mm']:.1f} "
        f"LR {g['tumor_lr_mm']:.1f} mm, hysteresis {g['hysteresis_mm']:.1f} mm -> {out_dir}"
        + (f" ({result.gt_note})" if result.gt_note else ""))


@app.command("export-gt")
def export_gt(
    run_dir: Annotated[Path, typer.Argument(help="A run folder whose ground truth is the chunked gt.zarr.")],
    out: Annotated[Optional[Path], typer.Option("--out", help="File to write (default RUN/gt.npz).")] = None,
) -> None:
    """Write a long run's chunked ground truth (gt.zarr) as gt.npz, the arrays a shorter run writes."""
    from twin.run.folder import ExportError, export_gt as export

    try:
        path = export(run_dir, out)
    except ExportError as error:
        _fail(str(error), 2)
    typer.echo(f"gt.npz -> {path} ({path.stat().st_size / 1e6:.1f} MB)")


@app.command()
def cohort(
    n: Annotated[int, typer.Option("--n", help="Patients to draw (>= 1).")],
    out: Annotated[Path, typer.Option("--out", help="Folder for patient_NN.toml and cohort.csv.")],
    seed: Annotated[int, typer.Option("--seed", help="Seed of every draw: same n and seed, same cohort.")] = 0,
    base: Annotated[Optional[Path], typer.Option("--base", help="Scenario whose sensor, pipeline and other "
                                                 "non-patient tables every patient keeps.")] = None,
    duration: Annotated[Optional[float], typer.Option("--duration", help="scenario.duration_s of every patient, s "
                                                      "(default: the base's).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace a cohort already in --out.")] = False,
) -> None:
    """Draw a virtual cohort: N scenario files whose patient tables come from the literature (twin/cohort.py)."""
    from twin.cohort import CohortError, write_cohort

    try:
        paths = write_cohort(n, seed, out, base, duration_s=duration, force=force)
    except CohortError as error:
        _fail(str(error), 2)
    typer.echo(f"{len(paths)} patients (seed {seed}) -> {out}/patient_*.toml, {out / 'cohort.csv'}")


@bench_app.command("sim")
def bench_sim(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    scenario: Annotated[Path, typer.Option(help="Scenario to time.")] = Path("scenes/regular.toml"),
    seconds: Annotated[float, typer.Option(help="Simulated seconds per measurement.")] = 20.0,
) -> None:
    """Real-time factor of the phantom, without and with Rerun saving."""
    from twin.bench.report import report
    from twin.bench.sim import bench_sim as measure

    report(measure(scenario, seconds), out)


@bench_app.command("run")
def bench_run(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    scenario: Annotated[Path, typer.Option(help="Scenario to run.")] = Path("scenes/regular.toml"),
    duration: Annotated[Optional[float], typer.Option("--duration", help="Override scenario.duration_s, s.")] = None,
    serial: Annotated[bool, typer.Option(help="Also run it on one thread (the lanes' gain, same run).")] = True,
    bare: Annotated[bool, typer.Option(help="Also time the bare phantom (twin bench sim's figure).")] = True,
) -> None:
    """The scenario end to end as `twin run` runs it: wall time per stage, realtime factor, CPU
    time (and the realtime factor it bounds), peak memory, file sizes, and same-run references
    (numpy yardstick, bare mj_step)."""
    from twin.bench.report import report
    from twin.bench.run import bench_run as measure

    result = measure(scenario, duration, serial=serial, bare=bare)
    width = max(len(k) for k in result["stages"])
    for name, v in result["stages"].items():
        typer.echo(f"  {name:<{width}}  {v['s']:8.2f} s  {v['cpu_s']:8.2f} CPU-s  {v['calls']:6d} calls  "
                   f"{v['ms_per_call']:9.2f} ms/call")
    report(result, out)


@bench_app.command("kinect")
def bench_kinect(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    frames: Annotated[int, typer.Option(help="Successive 30 Hz states timed.")] = 60,
) -> None:
    """ms per depth+color frame per camera at 512x424, and per Kinect pair (clean and noisy)."""
    from twin.bench.kinect import bench_kinect as measure
    from twin.bench.report import report

    report(measure(frames), out)


@bench_app.command("xray")
def bench_xray(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    scenario: Annotated[Optional[Path], typer.Option(help="Scenario whose phantom is imaged.")] = None,
    frames: Annotated[int, typer.Option(help="Pairs timed per configuration.")] = 20,
) -> None:
    """ms per DRR view at 256^2 and 512^2 and per 512^2 pair, on the deforming phantom."""
    from twin.bench.report import report
    from twin.bench.xray import bench_xray as measure

    report(measure(scenario, frames), out)


@bench_app.command("tracking")
def bench_tracking(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    frames: Annotated[int, typer.Option(help="Synthetic frames tracked per method and size (>= 3).")] = 40,
    repeats: Annotated[int, typer.Option(help="Trainings timed per regression method and size.")] = 7,
) -> None:
    """ms per frame and ms to train of 2DR and 3DR (and the baselines' ms per frame) at 256^2 and 512^2."""
    from twin.bench.report import report
    from twin.bench.tracking import bench_tracking as measure
    from twin.tracking import TrackingInputError

    try:
        result = measure(frames, repeats)
    except TrackingInputError as error:
        _fail(str(error), 2)
    report(result, out)


@bench_app.command("surface")
def bench_surface(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    scenario: Annotated[Optional[Path], typer.Option(help="Scenario with [kinect] and [surface].")] = None,
    frames: Annotated[int, typer.Option(help="Frame sets also run through the faithful path (>= 2).")] = 8,
    lle_frames: Annotated[int, typer.Option(help="Frames Algorithm 2 is fitted on (>= 40).")] = 1800,
) -> None:
    """ms per frame of each surface stage, faithful and fast, their voxel IoU, and the LLE fit time."""
    from twin.bench.report import report
    from twin.bench.surface import bench_surface as measure

    try:
        result = measure(scenario, frames, lle_frames)
    except ValueError as error:
        _fail(str(error), 2)
    report(result, out)


@bench_app.command("long-run")
def bench_long_run(
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON file to write.")] = None,
    scenario: Annotated[Path, typer.Option(help="Scenario (its markers on; Kinect and X-ray switched off).")] = Path("scenes/regular.toml"),
    seconds: Annotated[float, typer.Option(help="Simulated seconds of the long run.")] = 600.0,
    reference_seconds: Annotated[float, typer.Option(help="Simulated seconds of the same-run reference.")] = 20.0,
    work: Annotated[Optional[Path], typer.Option("--work", help="Folder for the runs (removed after; default: the temp dir).")] = None,
) -> None:
    """Peak memory (RSS) and wall time of a 10-minute run of the default phantom, its ground truth read back."""
    from twin.bench.long_run import bench_long_run as measure
    from twin.bench.report import report

    try:
        result = measure(scenario, seconds, reference_seconds, work)
    except (ValueError, RuntimeError) as error:
        _fail(str(error), 2)
    report(result, out)


@app.command()
def view(run_dir: Annotated[Path, typer.Argument(help="A run folder with recording.rrd.")]) -> None:
    """Open a run's recording in the Rerun viewer."""
    import subprocess

    rrd = run_dir / "recording.rrd"
    if not rrd.is_file():
        _fail(f"{rrd}: no recording (was the run made with --rerun none?)", 2)
    raise typer.Exit(subprocess.call([sys.executable, "-m", "rerun", str(rrd)]))


@app.command()
def sweep(
    file: Annotated[Path, typer.Argument(help="Sweep TOML file (one sweep table: name, base, axes, bounds).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Sweep folder (default runs/sweeps/NAME).")] = None,
    executor: Annotated[str, typer.Option("--executor", help="serial | process | ray")] = "process",
    workers: Annotated[Optional[int], typer.Option("--workers", help="Parallel points (default: all CPUs).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Keep points whose folder says ok; run the rest.")] = False,
    check: Annotated[bool, typer.Option("--check", help="Then check the sweep's bounds; exit 1 on a violation.")] = False,
) -> None:
    """Run every point of a sweep into DIR/points/<id>; write DIR/results.parquet and results.csv."""
    from twin.sweep import SweepError, check_sweep_dir, load_sweep, run_sweep

    out_dir = out
    try:
        spec = load_sweep(file)
        out_dir = out or Path("runs") / "sweeps" / spec.name
        summary = run_sweep(spec, out_dir, executor=executor, workers=workers, resume=resume,
                            progress=sys.stderr.isatty())
    except SweepError as error:
        _fail(str(error), 2)
    except KeyboardInterrupt:
        _fail(f"interrupted: every finished point is kept in {out_dir}; continue with --resume", 130)
    typer.echo(summary.line())
    if check:
        verdicts = check_sweep_dir(out_dir)
        for verdict in verdicts:
            if verdict.fails:
                typer.echo(verdict.line())
        failing = sum(v.fails for v in verdicts)
        xfail = {v.point for v in verdicts if v.kind == "xfail"}
        xpass = {v.point for v in verdicts if v.kind == "xpass"}
        typer.echo(f"bounds: {'FAIL' if failing else 'PASS'}: {failing} failing, expected failures at "
                   f"{len(xfail)} points, unexpected passes at {len(xpass)} (all in {out_dir / 'report.md'} "
                   "after twin report)")
        if failing:
            raise typer.Exit(1)


@app.command()
def report(
    sweep_dir: Annotated[Path, typer.Argument(help="A sweep folder (twin sweep --out).")],
    metric: Annotated[Optional[list[str]], typer.Option("--metric", help="Metric to plot (repeatable), e.g. xray.3dr.err3d_px_mean.")] = None,
) -> None:
    """Write SWEEP_DIR/report.md and report/*.png: each metric of interest against each axis."""
    from twin.report import write_report
    from twin.sweep import SweepError

    if not (sweep_dir / "plan.json").is_file():
        _fail(f"{sweep_dir}: not a sweep folder (no plan.json)", 2)
    try:
        path = write_report(sweep_dir, metric)
    except (SweepError, ValueError) as error:
        _fail(str(error), 2)
    typer.echo(f"report -> {path}")


if __name__ == "__main__":  # `python -m twin.cli ...`, the same as the `twin` console script
    app()
