"""Commands on one log: ``simulate``, ``replay``, ``calibrate``."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeAlias

import typer

from mfdiag._io import marker_holds, sha256_of, write_text
from mfdiag.cli._app import (
    DETECTOR_HELP,
    ESTIMATOR_HELP,
    AgentColOption,
    AgentsOption,
    Controller,
    Detector,
    Encoding,
    Estimator,
    FaultColOption,
    FaultOption,
    FaultyColOption,
    FaultyOption,
    MappingFileOption,
    ParamsOption,
    PinnedOption,
    TimeColOption,
    TimeFieldOption,
    TimeUnitOption,
    ToleranceOption,
    TopologyOption,
    UColOption,
    UOption,
    YColOption,
    YOption,
    _columns,
    _fail,
    _mapping,
    _params,
    _runs_progress,
    _scenario,
    _summary,
    _workers,
    app,
)
from mfdiag.exits import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_USAGE

if TYPE_CHECKING:
    from mfdiag.replay.engine import ReplayOptions


@app.command()
def simulate(
    out: Annotated[Path, typer.Option(help="Directory for log.mcap and log.parquet.")],
    scenario: Annotated[
        str, typer.Option(help="'paper' or a scenario TOML file (docs/files.md).")
    ] = "paper",
    controller: Annotated[
        Controller, typer.Option(help="A controller of 'mfdiag methods' (mf-dsmc: the paper's).")
    ] = "mf-dsmc",
    steps: Annotated[
        int | None, typer.Option(help="Number of steps K (default: the scenario's).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the sensor noise.")] = None,
    period: Annotated[float | None, typer.Option(help="Sampling period in seconds.")] = None,
    realtime: Annotated[
        bool, typer.Option(help="Write one step per period, flushing the MCAP log as it goes.")
    ] = False,
    chunk_size: Annotated[
        int, typer.Option(help="MCAP chunk size in bytes (a cut log loses at most one chunk).")
    ] = 256 * 1024,
    encoding: Annotated[
        Encoding,
        typer.Option(help="MCAP messages as JSON, or as ROS 2 CDR (smaller, far faster to read)."),
    ] = "json",
    params: ParamsOption = None,
    quiet: Annotated[bool, typer.Option(help="No progress or summary on stderr.")] = False,
) -> None:
    """Run the closed loop and write its log as MCAP and Parquet, ground truth included."""
    import time

    from mfdiag.datasets.scenario import closed_loop
    from mfdiag.logs import LogWriter

    sc = _params("simulate", params).apply(_scenario(scenario, steps, seed, period))
    try:
        writer = LogWriter(out, sc.log_meta(controller), live=realtime, chunk_size=chunk_size,
                           encoding=encoding)  # fmt: skip
    except OSError as exc:
        raise _fail(
            "simulate", f"cannot write to {out}: {exc.strerror or exc}; choose another --out"
        ) from None
    t0 = time.monotonic()
    written = 0
    every = max(sc.n_steps // 10, 1)  # progress in tenths of the run
    try:
        with _runs_progress("simulate", quiet or (sc.n_steps < 20_000 and not realtime)) as tick:
            for s in closed_loop(sc, controller):
                if realtime:
                    delay = t0 + s.k * sc.period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                writer.write(s)
                written += 1
                if tick is not None and written % every == 0:
                    tick(written - 1, sc.n_steps, "steps")
        writer.close()
    except KeyboardInterrupt:
        writer.abort()
        what = (
            f"{writer.mcap_path} holds the {written} steps written, unfinished (a replay "
            "reads them, then exits 4: the log is cut); no log.parquet"
            if realtime
            else "no log written"
        )
        raise _fail("simulate", f"interrupted; {what}", EXIT_INTERRUPTED) from None
    except OSError as exc:
        writer.abort()
        raise _fail("simulate", f"cannot write to {out}: {exc.strerror or exc}") from None
    except ValueError as exc:  # the closed loop diverged
        writer.abort()
        raise _fail("simulate", f"{exc}; no log written") from None
    if not quiet:
        typer.echo(
            f"wrote {writer.mcap_path} and {writer.parquet_path} "
            f"({sc.n_steps} steps, {sc.topology.n_agents} agents)",
            err=True,
        )


@app.command()
def replay(
    logs: Annotated[
        list[Path],
        typer.Argument(
            metavar="LOG",
            help="An MCAP, Parquet or CSV log, or several (on --workers processes), each "
            "into OUT/<its path below the logs' common folder, without its extension>/; a "
            "rerun of several skips those done before (their done.json).",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(help="Directory for the diagnosis files (of several logs: a folder each)."),
    ] = Path("replay-out"),
    detector: Annotated[Detector, typer.Option(help=DETECTOR_HELP)] = "lfd",
    estimator: Annotated[Estimator, typer.Option(help=ESTIMATOR_HELP)] = "lfd",
    start: Annotated[int, typer.Option(help="First step of the log to diagnose.")] = 0,
    end: Annotated[int | None, typer.Option(help="Stop before this step.")] = None,
    rate: Annotated[
        float | None, typer.Option(help="Pace at R x log time (default: as fast as possible).")
    ] = None,
    follow: Annotated[bool, typer.Option(help="Diagnose an MCAP log still being written.")] = False,
    idle_timeout: Annotated[
        float | None,
        typer.Option(help="With --follow: stop (exit 4) when the log has not grown for S s."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print metrics.json on stdout.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar or summary.")] = False,
    encoding: Annotated[
        Encoding,
        typer.Option(help="diagnosis.mcap's diagnosis topic as JSON, or as ROS 2 CDR (faster)."),
    ] = "json",
    mapping: MappingFileOption = None,
    u: UOption = None,
    y: YOption = None,
    reference: Annotated[
        str | None, typer.Option(metavar="TOPIC:FIELD", help="MCAP field of the reference.")
    ] = None,
    agents: AgentsOption = None,
    topology: TopologyOption = None,
    pinned: PinnedOption = None,
    time_col: TimeColOption = None,
    time_unit: TimeUnitOption = None,
    agent_col: AgentColOption = None,
    u_col: UColOption = None,
    y_col: YColOption = None,
    fault_col: FaultColOption = None,
    faulty_col: FaultyColOption = None,
    fault: FaultOption = None,
    faulty: FaultyOption = None,
    tolerance: ToleranceOption = None,
    time_field: TimeFieldOption = None,
    params: ParamsOption = None,
    workers: Annotated[
        int,
        typer.Option(
            help="With several logs: worker processes (default 0: all cores; 1: one "
            "after the other in this process)."
        ),
    ] = 0,
) -> None:
    """Diagnose a log (or several) sample by sample: alarms, fault estimates and metrics."""
    from mfdiag.replay.engine import ReplayOptions

    try:
        opts = ReplayOptions(
            detector=detector,  # checked by ReplayOptions against the registry
            estimator=estimator,
            start=start,
            end=end,
            rate=rate,
            encoding=encoding,
            monitor=_params("replay", params).monitor,
        )
    except ValueError as exc:
        raise _fail("replay", str(exc), EXIT_USAGE) from None
    cols = _columns(time_col, time_unit, agent_col, u_col, y_col, fault_col, faulty_col, tolerance,
                    (fault, faulty), time_field)  # fmt: skip
    mp = _mapping("replay", mapping, u, y, reference, agents, (topology, pinned), cols)
    show = not quiet and sys.stderr.isatty()
    if len(logs) == 1:
        code, lines = _replay_log(logs[0], out, opts, mp, show, quiet, as_json, follow,
                                  idle_timeout)  # fmt: skip
        for kind, line in lines:
            typer.echo(f"mfdiag replay: note: {line}" if kind else line, err=True)
        if code:
            raise typer.Exit(code)
        return
    for flag, given in (("--follow", follow), ("--rate", rate is not None), ("--json", as_json)):
        if given:
            raise _fail("replay", f"{flag} takes one log, not {len(logs)}", EXIT_USAGE)
    _replay_logs(logs, _outs(logs, out), out, opts, mp, quiet, _workers(workers))


def _replay_logs(
    logs: list[Path], outs: list[Path], out: Path, opts: ReplayOptions, mp: Any, quiet: bool,
    workers: int,
) -> None:  # fmt: skip
    """Several logs, each its own replay, ``workers`` at a time (on a pool whose jobs take
    a stop as a replay does, :func:`mfdiag._proc.run_jobs`); the summary line, and the
    largest of their exit codes. A log whose folder's done-marker stands (the same log,
    options and outputs: :func:`_run_key`) is not replayed again."""
    import dataclasses

    from mfdiag._proc import run_jobs
    from mfdiag.pipeline.registry import loads

    keys = [_run_key(log, opts, mp) for log in logs]
    before = {i for i, (o, key) in enumerate(zip(outs, keys, strict=True))
              if key is not None and marker_holds(o, o / DONE, {"run": key})}  # fmt: skip
    todo = [i for i in range(len(logs)) if i not in before]
    if before and not quiet:
        typer.echo(f"mfdiag replay: {len(before)} of {len(logs)} logs were diagnosed before "
                   f"into {out} (each folder's {DONE}: the same log, options and outputs); "
                   f"replaying the other {len(todo)}", err=True)  # fmt: skip
    workers = min(workers, max(len(todo), 1))
    if workers > 1:  # a core for each log: no background writer beside it
        opts = dataclasses.replace(opts, background_writer=False)
    # a bar (or a line) per log done, not one per log's steps
    jobs = [(logs[i], outs[i], keys[i], opts, mp, quiet, f"{logs[i]}: ") for i in todo]
    preload: tuple[str | Callable[[], object], ...] = (
        "mfdiag.replay.engine",
        *loads([("detector", opts.detector), ("estimator", opts.estimator)]),
    )
    codes: dict[int, int] = dict.fromkeys(before, 0)
    noted: dict[str, list[tuple[Path, str]]] = {}  # a note's kind: the logs it was said of
    try:
        with _runs_progress("replay", quiet) as tick:
            for j, (code, lines) in run_jobs(_replay_marked, jobs, workers, preload=preload,
                                             finish=True):  # fmt: skip
                log = logs[todo[j]]
                for kind, line in lines:  # each log's errors at once, as it finishes
                    if kind:
                        noted.setdefault(kind, []).append((log, line))
                    else:
                        typer.echo(line, err=True)
                codes[todo[j]] = code
                if tick is not None:
                    kinds = [kind for kind, _ in lines if kind]
                    tick(len(codes) - len(before) - 1, len(todo),
                         f"{log} (notes: {', '.join(kinds)})" if kinds else str(log))  # fmt: skip
                if code == EXIT_INTERRUPTED and workers == 1:  # the replay took the stop
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        _say_notes(noted, len(logs))
        cut = sum(c == EXIT_INTERRUPTED for c in codes.values())
        raise _fail(
            "replay",
            f"interrupted: {sum(c == 0 for c in codes.values())} of {len(logs)} logs diagnosed "
            f"completely{_before(before)}, {cut} cut short (their outputs complete up to the "
            f"stop), {len(logs) - len(codes)} not started; rerun for those",
            EXIT_INTERRUPTED,
        ) from None
    _say_notes(noted, len(logs))
    if not quiet:
        bad = [f"{logs[i]} (exit {c})" for i, c in sorted(codes.items()) if c]
        typer.echo(f"mfdiag replay: {len(logs) - len(bad)} of {len(logs)} logs diagnosed "
                   f"completely into {out}{_before(before)}"
                   + (f"; not: {', '.join(bad)}" if bad else ""), err=True)  # fmt: skip
    if max(codes.values()):
        raise typer.Exit(max(codes.values()))


def _before(before: set[int]) -> str:
    return f" ({len(before)} of them before this run)" if before else ""


#: what a replay says for stderr, in order: (kind, text), kind "" for an error or a stop
#: (the whole line), else a note's (the metrics.json key it explains) with its text
Said: TypeAlias = list[tuple[str, str]]


def _say_notes(noted: dict[str, list[tuple[Path, str]]], n_logs: int) -> None:
    """Each kind of note said of several logs, once: how many logs, and the first's text
    (each log's own figures are in its metrics.json)."""
    for kind, said in noted.items():
        log, text = said[0]
        typer.echo(f"mfdiag replay: note on {len(said)} of {n_logs} logs ({kind}), as on "
                   f"{log}: {text}", err=True)  # fmt: skip


#: a log's folder, once a replay of several logs has diagnosed it completely: its run key
#: and the checksums of its outputs, written last (docs/files.md)
DONE = "done.json"


def _run_key(log: Path, opts: ReplayOptions, mp: Any) -> str | None:
    """What the outputs of ``log``'s replay depend on, hashed: mfdiag's version, the log
    (its resolved path, size and modification time), the replay's options (but the
    writer's process: it writes the same bytes) and the mapping (a CSV topology by its
    bytes); None for a log that cannot be looked at (its replay says why)."""
    import dataclasses
    import hashlib

    from mfdiag import __version__
    from mfdiag._config import to_dict
    from mfdiag.pipeline.topology import Topology

    def plain(v: Any) -> Any:  # the mapping's topology by its edges
        return v.to_dict() if isinstance(v, Topology) else str(v)

    try:
        st = log.stat()
        csv = mp.topology_csv
        body = {
            "mfdiag_version": __version__,
            "log": [str(log.resolve()), st.st_size, st.st_mtime_ns],
            "options": {k: v for k, v in to_dict(opts).items() if k != "background_writer"},
            "mapping": {f.name: getattr(mp, f.name) for f in dataclasses.fields(mp)},
            "topology_csv": None if csv is None else sha256_of(Path(csv[0])),
        }
    except OSError:
        return None
    text = json.dumps(body, sort_keys=True, default=plain)
    return hashlib.sha256(text.encode()).hexdigest()


def _replay_marked(
    log: Path, out: Path, key: str | None, opts: ReplayOptions, mp: Any, quiet: bool, tag: str
) -> tuple[int, Said]:
    """:func:`_replay_log` of one of several logs; once it is diagnosed completely, its
    done-marker (:data:`DONE`)."""
    from mfdiag.replay.outputs import DIAGNOSIS_FILES

    code, lines = _replay_log(log, out, opts, mp, False, quiet, tag=tag)
    if code == 0 and key is not None:
        try:
            files = [{"path": name, "sha256": sha256_of(out / name)}
                     for name in (*DIAGNOSIS_FILES, "metrics.json")]  # fmt: skip
            marker = {"run": key, "log": str(log), "files": files}
            write_text(out / DONE, json.dumps(marker, indent=2) + "\n")
        except KeyboardInterrupt:  # its outputs are whole, but unmarked: a rerun redoes it
            lines.append((
                "", f"mfdiag replay: {tag}interrupted while its outputs in {out} were being "
                "checksummed; they are complete, but a rerun replays it again"
            ))  # fmt: skip
            return EXIT_INTERRUPTED, lines
    return code, lines


def _outs(logs: list[Path], out: Path) -> list[Path]:
    """Each log's output directory: ``out`` / its path below the logs' common folder,
    without its extension; a usage error where two would share one."""
    import os

    paths = [log.resolve() for log in logs]
    base = Path(os.path.commonpath([p.parent for p in paths]))
    outs = [out / p.relative_to(base).with_suffix("") for p in paths]
    seen: dict[Path, Path] = {}
    for log, o in zip(logs, outs, strict=True):
        if o in seen:
            raise _fail("replay", f"{seen[o]} and {log} would both write to {o}; give the logs "
                        "distinct names", EXIT_USAGE)  # fmt: skip
        seen[o] = log
    return outs


def _replay_log(
    log: Path, out: Path, opts: ReplayOptions, mp: Any, show: bool, quiet: bool,
    as_json: bool = False, follow: bool = False, idle_timeout: float | None = None,
    tag: str = "",
) -> tuple[int, Said]:  # fmt: skip
    """Replay one log into ``out``: its exit code, and what the replay says for stderr
    (:data:`Said`: its error, each after ``tag`` unless it names the log already, and its
    notes)."""
    import dataclasses

    from mfdiag.logs import LogError, open_log
    from mfdiag.replay.engine import replay as run_replay

    lines: Said = []

    def say(message: str) -> None:
        named = message.startswith(str(log))  # a LogError's: the file, then the record
        lines.append(("", f"mfdiag replay: {'' if named else tag}{message}"))

    def note(kind: str, text: str) -> None:
        lines.append((kind, text))

    if not follow and _small(log):  # forking the writer would cost more than it saves
        opts = dataclasses.replace(opts, background_writer=False)
    try:
        source = open_log(log, mp, follow=follow, idle=idle_timeout)
    except LogError as exc:
        say(str(exc))
        return exc.exit_code, lines
    except KeyboardInterrupt:
        say("interrupted before the first step")
        return EXIT_INTERRUPTED, lines
    try:
        if show:
            from rich.console import Console
            from rich.progress import Progress

            with Progress(console=Console(stderr=True), transient=True) as bar:
                task = bar.add_task(f"replay {log.name}", total=source.progress()[1])

                def tick(_: int) -> None:
                    done, total = source.progress()
                    bar.update(task, completed=done, total=total)

                result = run_replay(source, out, opts, tick)
        else:
            result = run_replay(source, out, opts)
    except LogError as exc:  # parameters that do not fit the log: nothing written
        say(str(exc))
        return exc.exit_code, lines
    except KeyboardInterrupt:  # while its output files were opened: none is left
        say("interrupted before the first step")
        return EXIT_INTERRUPTED, lines
    except OSError as exc:
        say(f"cannot write to {out}: {exc.strerror or exc}; choose another --out")
        return EXIT_BAD_INPUT, lines
    if show and not tag:  # a table per log only for one
        _summary(result)
    from mfdiag.pipeline.registry import get

    uses_graph = (
        get("detector", opts.detector).uses_graph or get("estimator", opts.estimator).uses_graph
    )
    if source.topology_source == "default" and uses_graph:
        note(
            "topology",
            "the log names no topology; the paper's methods used the "
            "default (every agent hears every other, agent 0 pinned; metrics.json: "
            '"topology": "default"); give the real one with --topology FILE',
        )
    if source.integrity != "checksums":
        what = (
            "a CSV carries no checksum"
            if source.integrity == "none"
            else ("its writer's CRCs are checked where it wrote them")
        )
        note(
            "integrity",
            f"{log.name} is not an mfdiag log: {what}, so damage that "
            'still decodes is read as data (metrics.json: "integrity": '
            f'"{source.integrity}")',
        )
    online = [name for name, how in result.metrics["calibration"].items() if how == "online"]
    if online and not quiet and result.metrics["complete"]:  # an error stays one line
        note(
            "calibration",
            f"{' and '.join(online)} calibrated online on this log's first "
            "steps, so the false-alarm rate is only roughly the one asked (metrics.json: "
            '"calibration"); calibrate on fault-free logs (mfdiag calibrate) and pass --params',
        )
    complete = result.metrics["complete"]  # an error or an interrupt stays one line
    near = _envelope_note(result.metrics)
    if near and not quiet and complete:
        note("envelope", near)
    if result.metrics["filled_messages"] and complete:
        note("filled_messages", _filled_note(result.metrics["filled_messages"]))
    if result.metrics["silent_samples"] and complete:
        note(
            "silent_samples",
            f"{result.metrics['silent_samples']} agent-samples not "
            "diagnosed: an agent's own messages were lost in more than 4 steps in a row, or "
            'before its first (metrics.json: "silent_samples"; estimates.parquet: ready '
            "false); the other agents went on, and LFD restarts an agent when it is back; the "
            "paper's methods run on its last values",
        )
    if result.metrics["unaligned_messages"]:
        note(
            "unaligned_messages",
            f"{result.metrics['unaligned_messages']} messages dropped: "
            "no step within --tolerance had every agent's sample for them (metrics.json: "
            '"unaligned_messages"); after an outage (metrics.json "gaps") LFD restarts its '
            "lags and is not ready for 8 steps; the paper's methods run on across the gap",
        )
    if as_json:
        sys.stdout.write(json.dumps(result.metrics, indent=2) + "\n")
    if result.error is not None:
        say(f"{result.error} (outputs in {out} cover steps before it)")
        return result.error.exit_code, lines
    if result.interrupted:
        say(f"interrupted after {result.steps} steps; outputs in {out} are complete up to there")
        return EXIT_INTERRUPTED, lines
    return 0, lines


#: a log file smaller than this is replayed with its outputs written in the replay's own
#: process, not a forked writer: about 3,000 steps of 3 agents in JSON (README, "Speed")
SMALL_LOG = 512 * 1024


def _small(log: Path) -> bool:
    try:
        return log.stat().st_size < SMALL_LOG
    except OSError:  # its replay says why
        return False


def _filled_note(count: int) -> str:
    return (
        f"{count} lost message{' was' if count == 1 else 's were'} filled (or null or NaN "
        "fields): their fields interpolated linearly in time "
        "between the steps before and after (a step with one waits for the next; "
        'metrics.json: "filled_messages")'
    )


def _envelope_note(metrics: dict[str, Any]) -> str | None:
    """What replay says when alarms came where an agent's u or y was beyond the range of
    the calibration data (metrics.json ``envelope``), or None."""
    env = metrics.get("envelope")
    if not env or not any(env["alarm_samples_outside"]):
        return None
    near = env["alarm_samples_outside"]
    agents = [i for i, v in enumerate(near) if v]
    labels = metrics["agent_labels"]
    widths = [env["max_beyond"][i] for i in agents]
    far = "a range of zero width" if None in widths else f"{max(widths):.2g} range widths"
    data = "the calibration data"
    if env["calibration"] == "online":
        data = "the online calibration's data, this log's first steps,"
    return (
        f"{sum(near)} of the {metrics['methods'][metrics['detector']]['alarm_samples']} alarm "
        f"samples came at most {env['window_steps']} steps after an agent's u or y was beyond "
        f"the range of {data} (agent{'s' if len(agents) > 1 else ''} "
        f"{', '.join(str(labels[i]) for i in agents[:5])}{', …' if len(agents) > 5 else ''}; "
        f"up to {far} beyond): there the data model extrapolates, and the data cannot tell "
        "a fault from operation the calibration never saw; if it was normal, calibrate on "
        "logs that cover it "
        '(metrics.json: "envelope")'
    )


@app.command()
def calibrate(
    logs: Annotated[
        list[Path], typer.Argument(help="Logs of normal operation (MCAP, Parquet, CSV).")
    ],
    out: Annotated[Path, typer.Option(help="The parameter file to write.")] = Path("calib.toml"),
    far: Annotated[
        float, typer.Option(help="Requested per-sample false-alarm probability.")
    ] = 0.001,
    mapping: MappingFileOption = None,
    u: UOption = None,
    y: YOption = None,
    agents: AgentsOption = None,
    topology: TopologyOption = None,
    pinned: PinnedOption = None,
    time_col: TimeColOption = None,
    time_unit: TimeUnitOption = None,
    agent_col: AgentColOption = None,
    u_col: UColOption = None,
    y_col: YColOption = None,
    fault_col: FaultColOption = None,
    faulty_col: FaultyColOption = None,
    tolerance: ToleranceOption = None,
    time_field: TimeFieldOption = None,
    params: ParamsOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress or summary on stderr.")] = False,
) -> None:
    """Learn LFD's data model and threshold, the Kalman filter's Q, R and gate and the
    calibrated MF-DSMO's level from fault-free logs; write a parameter file."""
    import dataclasses

    from mfdiag.calibrate import CalibrationError, calibrate_logs
    from mfdiag.params import write_params

    base = _params("calibrate", params)
    try:
        lfd = dataclasses.replace(base.monitor.lfd, far=far)
    except ValueError as exc:
        raise _fail("calibrate", str(exc), EXIT_USAGE) from None
    cols = _columns(time_col, time_unit, agent_col, u_col, y_col, fault_col, faulty_col, tolerance,
                    time_field=time_field)  # fmt: skip
    mp = _mapping("calibrate", mapping, u, y, None, agents, (topology, pinned), cols)
    try:
        with _runs_progress("calibrate", quiet or as_json or len(logs) < 2) as tick:
            settings = dataclasses.replace(base.monitor, lfd=lfd)
            cal, summary = calibrate_logs(logs, mp, settings, tick)
    except CalibrationError as exc:
        raise _fail("calibrate", str(exc), exc.exit_code) from None
    except KeyboardInterrupt:
        raise _fail("calibrate", "interrupted; nothing written", EXIT_INTERRUPTED) from None
    merged = dataclasses.replace(base, monitor=cal)
    try:
        write_params(merged, out, "mfdiag calibrate " + " ".join(str(p) for p in logs))
    except OSError as exc:
        raise _fail("calibrate", f"cannot write {out}: {exc.strerror or exc}") from None
    if summary["unaligned_messages"] and not quiet:
        typer.echo(
            f"mfdiag calibrate: note: {summary['unaligned_messages']} messages dropped (no "
            "step within --tolerance had every agent's sample); calibrated on the stretches "
            f"between {summary['gaps']} outages, {summary['steps_left_out']} steps in ones "
            "too short left out",
            err=True,
        )
    if summary["filled_messages"] and not quiet:
        typer.echo(f"mfdiag calibrate: note: {_filled_note(summary['filled_messages'])}", err=True)
    if summary["silent_steps"] and not quiet:
        typer.echo(
            f"mfdiag calibrate: note: {summary['silent_steps']} steps left out: an agent's own "
            "messages were lost in more than 4 steps in a row there, or before its first (its "
            "values would be held ones)",
            err=True,
        )
    if any(summary["input_delay"]) and not quiet:
        from mfdiag.pipeline.lfd import DMAX

        edge = [i for i, d in enumerate(summary["input_delay"]) if d == DMAX]
        more = (f"; agent(s) {edge} at the most looked for, {DMAX}: their dead time may be "
                f"longer than the {DMAX + 8} steps LFD reaches" if edge else "")  # fmt: skip
        typer.echo(
            f"mfdiag calibrate: note: an input delay d per agent, {summary['input_delay']}: "
            f'LFD\'s input lags start at u(k-d-1) (docs/methods.md, "Input delay"){more}',
            err=True,
        )
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
    elif not quiet:
        typer.echo(
            f"calibrated {summary['n_agents']} agent{'' if summary['n_agents'] == 1 else 's'} "
            f"on {sum(summary['steps'])} steps "
            f"for a false-alarm rate of {far:g}; wrote {out}",
            err=True,
        )
