"""`mfdiag simulate` and `mfdiag replay` from the command line: outputs, exit codes, errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from mfdiag.cli import app

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    res = CliRunner().invoke(
        app, ["simulate", "--out", str(out), "--steps", "300", "--chunk-size", "4096"]
    )
    assert res.exit_code == 0, res.output
    return out


def run(*args: str) -> tuple[int, str, str]:
    res = CliRunner(env={"TERM": "dumb"}).invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


def test_simulate_then_replay_json(sim: Path, tmp_path: Path) -> None:
    code, out, _ = run("replay", str(sim / "log.mcap"), "--out", str(tmp_path), "--json",
                       "--detector", "mf-dsmo", "--estimator", "mf-dfosme")  # fmt: skip
    assert code == 0
    metrics = json.loads(out)
    assert metrics == json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["steps"] == 300 and metrics["complete"] is True
    assert metrics["methods"]["mf-dsmo"]["first_alarm_step"] == [162, 151, 151]
    assert {p.name for p in tmp_path.iterdir()} == {
        "alarms.parquet", "estimates.parquet", "diagnosis.mcap", "metrics.json",
    }  # fmt: skip


def test_replay_ref28_and_window(sim: Path, tmp_path: Path) -> None:
    code, out, _ = run(
        "replay", str(sim / "log.parquet"), "--out", str(tmp_path), "--estimator", "ref28",
        "--start", "100", "--end", "250", "--json", "--quiet",
    )  # fmt: skip
    assert code == 0
    m = json.loads(out)
    assert m["steps"] == 150 and m["estimator"] == "ref28"
    assert m["methods"]["ref28"]["estimation_rmse"] > 0


def test_simulate_scenario_file_with_overrides(tmp_path: Path) -> None:
    code, _, err = run(
        "simulate", "--scenario", str(EXAMPLES / "ring10.toml"), "--out", str(tmp_path),
        "--steps", "50", "--seed", "3", "--controller", "mfac",
    )  # fmt: skip
    assert code == 0, err
    df = pd.read_parquet(tmp_path / "log.parquet")
    assert len(df) == 500 and df["agent"].nunique() == 10
    meta = json.loads(pq.read_schema(tmp_path / "log.parquet").metadata[b"mfdiag"])
    assert meta["controller"] == "mfac" and meta["seed"] == "3"
    assert json.loads(meta["scenario"])["n_steps"] == 50


@pytest.mark.parametrize(
    ("args", "code", "words"),
    [
        (["replay", "nope.mcap"], 3, "no such file"),
        (["replay", "{bad_toml}"], 3, "not an MCAP, Parquet or .csv file"),
        (["replay", "{cut}"], 4, "log cut at byte"),
        (["replay", "{mcap}", "--estimator", "kalman"], 2, "'kalman' is not one of 'kf'"),
        (["replay", "{mcap}", "--mapping", "{bad_toml}"], 3, "not valid TOML"),
        (["simulate", "--out", "{tmp}/s", "--scenario", "{bad_toml}"], 3, "not valid TOML"),
        (["simulate", "--out", "{tmp}/s", "--scenario", "{bad_key}"], 3, "unknown key 'lam9'"),
        (["simulate", "--out", "{tmp}/s", "--scenario", "{diverging}"], 3, "diverged at step"),
        # option values are usage errors (exit 2) for every option (were 3 for these two)
        # (the choices come from the registry and --help lists them)
        (["tune", "--target", "nope", "--out", "{tmp}/t"], 2, "'nope' is not one of 'control"),
        (["replay", "{mcap}", "--time-unit", "years"], 2, "'years' is not one of 'ns', 'us'"),
        (["simulate", "--out", "{tmp}/s", "--controller", "pid"], 2, "not one of 'mf-dsmc'"),
        (["reproduce", "--out", "{tmp}/r", "--format", "gif"], 2, "not one of 'png'"),
        (["replay", "{mcap}", "--topology", "{bad_toml}", "--pinned", "1"], 2, "--pinned goes"),
        # refused before allocating (it asked for 7.28 TiB)
        (["simulate", "--out", "{tmp}/s", "--steps", "1000000000000"], 3, "n_steps must be"),
    ],
)
def test_bad_input_is_one_line_and_an_exit_code(
    sim: Path, tmp_path: Path, args: list[str], code: int, words: str
) -> None:
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("this is = = not toml")
    bad_key = tmp_path / "key.toml"
    bad_key.write_text("o0 = [0, 0, 0]\n[mf_dsmc]\nlam9 = 1\n")
    diverging = tmp_path / "div.toml"
    diverging.write_text(  # a ring at q = 1: its bipartite mode diverges (D14)
        (EXAMPLES / "ring10.toml").read_text().replace("reach = 0.7", "reach = 1.0")
    )
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((sim / "log.mcap").read_bytes()[:30000])
    subs = {
        "{bad_toml}": str(bad_toml), "{bad_key}": str(bad_key), "{diverging}": str(diverging),
        "{cut}": str(cut), "{mcap}": str(sim / "log.mcap"), "{tmp}": str(tmp_path),
    }  # fmt: skip
    argv = [subs.get(a, a.replace("{tmp}", str(tmp_path))) for a in args]
    if argv[0] == "replay":
        argv += ["--out", str(tmp_path / "out")]
    got, _, err = run(*argv)
    assert got == code, err
    assert words in err
    if code != 2:  # typer's own usage errors are boxed; ours are one line, no traceback
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    if words == "log cut at byte":  # the outputs cover the steps before the cut
        m = json.loads((tmp_path / "out" / "metrics.json").read_text())
        assert m["complete"] is False and 0 < m["steps"] < 300
        est = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
        assert len(est) == 3 * m["steps"]


def test_a_stop_inside_a_finalizer_is_delivered_again(capsys: pytest.CaptureFixture[str]) -> None:
    """A KeyboardInterrupt raised while a finalizer runs would end the finalizer only and
    be printed as ignored; the command's hook delivers it again, quietly."""
    import sys

    from mfdiag.cli import _unraisable

    class Dies:
        def __del__(self) -> None:
            raise KeyboardInterrupt

    import signal

    from mfdiag.exits import _stop

    old, sys.unraisablehook = sys.unraisablehook, _unraisable
    old_term = signal.signal(signal.SIGTERM, _stop)  # as main() sets it
    reached = 0
    try:
        with pytest.raises(KeyboardInterrupt):
            Dies()  # finalised at once: its KeyboardInterrupt is unraisable
            while reached < 10**8:  # the stop comes back here
                reached += 1
    finally:
        sys.unraisablehook = old
        signal.signal(signal.SIGTERM, old_term)
    assert reached < 10**8 - 1
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_ctrl_c_on_follow_exits_130_with_valid_outputs(tmp_path: Path, signame: str) -> None:
    """A real SIGINT (or SIGTERM, handled alike) to `mfdiag replay --follow` of a log that
    is still being written; its background writer process ends with it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    exe = [sys.executable, "-c", "from mfdiag.cli import main; main()"]
    env = {**os.environ, "TERM": "dumb"}
    sim = subprocess.Popen(
        [*exe, "simulate", "--out", str(tmp_path / "s"), "--realtime", "--period", "0.01"],
        env=env, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    # a shell's background job ignores SIGINT, and a child keeps that; a terminal's Ctrl-C
    # reaches a process that has the default handler, so the replay gets that one
    rep = subprocess.Popen(
        [*exe, "replay", str(tmp_path / "s" / "log.mcap"), "--follow", "--out",
         str(tmp_path / "out")],
        env=env, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    # replaying: its background writer is running (Linux). A start-up helper process (a
    # library probing the system) can be a child for a moment: wait for one that stays
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        first = set(_children(rep.pid))
        time.sleep(0.3)
        if first & set(_children(rep.pid)):
            break
    time.sleep(1.0)  # about 50-100 of the 400 steps are written by then
    children = _children(rep.pid)
    assert children or not sys.platform.startswith("linux")  # the background writer
    rep.send_signal(getattr(signal, signame))
    _, err = rep.communicate(timeout=30)
    sim.kill()
    sim.wait()
    assert rep.returncode == 130, err
    assert "interrupted after" in err and len(err.strip().splitlines()) == 1
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["stopped_by"] == "interrupted" and 0 < m["steps"] < 400
    est = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
    assert len(est) == 3 * m["steps"] and list(est["k"].unique()) == list(range(m["steps"]))
    assert not list((tmp_path / "out").glob("*.tmp"))
    time.sleep(0.5)
    assert not [c for c in children if os.path.exists(f"/proc/{c}")], children


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux /proc; empty elsewhere)."""
    task = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in task.read_text().split()] if task.exists() else []


def test_several_logs_replay_each_as_alone(sim: Path, tmp_path: Path) -> None:
    """`mfdiag replay A B C D` replays each log into OUT/<its path below the logs' common
    folder, without its extension>, the same bytes as a replay of it alone; a damaged log
    (C, cut) and a missing one (D) do not stop the others: each says its one line, the
    summary names them, and the exit code is the largest of theirs (4)."""
    from mfdiag.replay.outputs import DIAGNOSIS_FILES

    (tmp_path / "fleet" / "r1").mkdir(parents=True)
    a, b = tmp_path / "fleet" / "r1" / "log.mcap", tmp_path / "fleet" / "b.parquet"
    cut = tmp_path / "fleet" / "cut.mcap"
    a.write_bytes((sim / "log.mcap").read_bytes())
    b.write_bytes((sim / "log.parquet").read_bytes())
    cut.write_bytes((sim / "log.mcap").read_bytes()[:30000])
    missing = tmp_path / "fleet" / "nope.mcap"
    code, _, err = run("replay", str(a), str(b), str(cut), str(missing), "--out",
                       str(tmp_path / "all"), "--detector", "mf-dsmo")  # fmt: skip
    assert code == 4, err
    lines = err.strip().splitlines()
    assert sum("log cut at byte" in x for x in lines) == 1
    assert sum(f"{missing}: no such file" in x for x in lines) == 1
    assert lines[-1].startswith("mfdiag replay: 2 of 4 logs diagnosed completely")
    assert f"{cut} (exit 4)" in lines[-1] and f"{missing} (exit 3)" in lines[-1]
    assert "Traceback" not in err
    for log, sub in ((a, "r1/log"), (b, "b"), (cut, "cut")):
        alone = tmp_path / f"alone-{log.stem}"
        run("replay", str(log), "--out", str(alone), "--detector", "mf-dsmo")
        for name in (*DIAGNOSIS_FILES, "metrics.json"):
            assert (tmp_path / "all" / sub / name).read_bytes() == (alone / name).read_bytes()
    assert not (tmp_path / "all" / "nope").exists()


def test_several_logs_rerun_replays_only_what_is_not_done(sim: Path, tmp_path: Path) -> None:
    """Each log diagnosed completely among several gets OUT/<it>/done.json (its run key and
    its outputs' checksums); a rerun (here one after the other, the first on 2 workers)
    skips the logs whose marker stands, and replays a log that changed (its time), whose
    outputs were damaged, or under other options. Each kind of note is said once."""
    logs = [tmp_path / f"{name}.mcap" for name in ("a", "b", "c")]
    for log in logs:
        log.write_bytes((sim / "log.mcap").read_bytes())
    out = tmp_path / "o"
    cmd = ("replay", *map(str, logs), "--out", str(out), "--workers", "1", "--detector", "mf-dsmo")
    code, _, err = run(*cmd[:-3], "2", *cmd[-2:])  # the markers written on a pool
    assert code == 0 and "before" not in err, err
    # each kind of note once, after the logs' lines, not once per log
    lines = err.strip().splitlines()
    assert sorted(x.split("] ")[1] for x in lines[:3]) == [
        f"{log} (notes: calibration, envelope)" for log in logs
    ]  # a line per log, in the order they finished, naming its notes
    notes = [x for x in lines if "note" in x and not x.startswith("[")]
    assert len(notes) == 2 and all(
        x.startswith("mfdiag replay: note on 3 of 3 logs (") for x in notes
    )
    assert "(calibration), as on" in notes[0] and "(envelope), as on" in notes[1]
    first = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    marker = json.loads((out / "a" / "done.json").read_text())
    assert [f["path"] for f in marker["files"]] == [
        "estimates.parquet", "alarms.parquet", "diagnosis.mcap", "metrics.json",
    ]  # fmt: skip
    code, _, err = run(*cmd)
    assert code == 0
    assert err.strip().splitlines() == [
        f"mfdiag replay: 3 of 3 logs were diagnosed before into {out} (each folder's "
        "done.json: the same log, options and outputs); replaying the other 0",
        f"mfdiag replay: 3 of 3 logs diagnosed completely into {out} (3 of them before this run)",
    ]
    import os

    st = logs[1].stat()
    os.utime(logs[1], ns=(st.st_atime_ns, st.st_mtime_ns + 1))  # b rewritten in place
    est = out / "c" / "estimates.parquet"
    est.write_bytes(est.read_bytes()[:-1] + b"!")  # c's outputs damaged
    code, _, err = run(*cmd)
    assert code == 0
    assert "1 of 3 logs were diagnosed before" in err and "(1 of them before this run)" in err
    assert f"] {logs[1]} (notes" in err and f"] {logs[2]} (notes" in err
    assert f"] {logs[0]}" not in err  # a's marker stood
    again = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert (
        json.loads(again.pop(out / "b" / "done.json"))["run"]
        != json.loads(first.pop(out / "b" / "done.json"))["run"]
    )  # b's key holds its time
    assert again == first  # the same outputs again, c's whole
    code, _, err = run(*cmd[:-1], "lfd")  # other options: every log again
    assert code == 0 and "before" not in err
    assert json.loads((out / "a" / "metrics.json").read_text())["detector"] == "lfd"


def test_a_small_log_is_written_without_a_writer_process(sim: Path, tmp_path: Path) -> None:
    """A log under SMALL_LOG bytes is replayed with its outputs written in the replay's
    process (forking the writer cost more than it saved), a larger one (here: the limit
    lowered) with the forked writer; the same bytes either way."""
    import mfdiag.cli.run as cli_run
    import mfdiag.replay.engine as engine
    from mfdiag.replay.outputs import DIAGNOSIS_FILES

    real, used = engine.replay, []

    def spy(source: Any, out: Path, opts: Any, on_progress: Any = None) -> Any:
        used.append(opts.background_writer)
        return real(source, out, opts, on_progress)

    log = sim / "log.mcap"
    assert log.stat().st_size < cli_run.SMALL_LOG
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(engine, "replay", spy)
        assert run("replay", str(log), "--out", str(tmp_path / "a"), "--quiet")[0] == 0
        mp.setattr(cli_run, "SMALL_LOG", 0)
        assert run("replay", str(log), "--out", str(tmp_path / "b"), "--quiet")[0] == 0
    assert used == [False, True]
    for name in (*DIAGNOSIS_FILES, "metrics.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_several_logs_refuse_what_takes_one(sim: Path, tmp_path: Path) -> None:
    """--json, --follow and --rate take one log; two logs that would write to one folder
    (log.mcap and log.parquet beside it) are refused before anything is written."""
    logs = [str(sim / "log.mcap"), str(sim / "log.parquet")]
    for flag in (["--json"], ["--follow"], ["--rate", "2"]):
        code, _, err = run("replay", logs[0], logs[0], *flag, "--out", str(tmp_path / "o"))
        assert code == 2 and f"{flag[0]} takes one log, not 2" in err
    code, _, err = run("replay", *logs, "--out", str(tmp_path / "o"))
    assert code == 2 and "would both write to" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_stop_in_the_second_of_three_logs(sim: Path, tmp_path: Path) -> None:
    """A stop while the second of three logs replays (one after the other): the first is
    complete, the second's outputs hold the steps replayed and say so, the third is not
    started; its line and the count, exit 130. (The engine stops as on Ctrl-C: an interrupt
    raised after its 100th step.)"""
    import mfdiag.replay.engine as engine

    real = engine.replay
    calls = []

    def stopping(source: Any, out: Path, opts: Any, on_progress: Any = None) -> Any:
        calls.append(out)
        if len(calls) != 2:
            return real(source, out, opts, on_progress)

        def tick(done: int) -> None:
            if done >= 100:
                raise KeyboardInterrupt

        return real(source, out, opts, tick)

    logs = [tmp_path / f"{name}.mcap" for name in ("a", "b", "c")]
    for log in logs:
        log.write_bytes((sim / "log.mcap").read_bytes())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(engine, "replay", stopping)
        code, _, err = run("replay", *map(str, logs), "--out", str(tmp_path / "o"), "--quiet",
                           "--workers", "1")  # fmt: skip
    assert code == 130, err
    m = json.loads((tmp_path / "o" / "b" / "metrics.json").read_text())
    assert m["stopped_by"] == "interrupted" and 0 < m["steps"] < 300
    assert err.strip().splitlines() == [
        f"mfdiag replay: {logs[1]}: interrupted after {m['steps']} steps; outputs in "
        f"{tmp_path / 'o' / 'b'} are complete up to there",
        "mfdiag replay: interrupted: 1 of 3 logs diagnosed completely, 1 cut short (their "
        "outputs complete up to the stop), 1 not started; rerun for those",
    ]
    assert json.loads((tmp_path / "o" / "a" / "metrics.json").read_text())["complete"]
    assert not (tmp_path / "o" / "c").exists()
    assert (tmp_path / "o" / "a" / "done.json").exists()
    assert not (tmp_path / "o" / "b" / "done.json").exists()
    code, _, err = run("replay", *map(str, logs), "--out", str(tmp_path / "o"), "--workers", "1")
    assert code == 0 and "1 of 3 logs were diagnosed before" in err, err
    assert json.loads((tmp_path / "o" / "b" / "metrics.json").read_text())["steps"] == 300


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_stop_to_several_logs_on_two_workers(tmp_path: Path, signame: str) -> None:
    """SIGTERM to `mfdiag replay A B C D --workers 2` alone (a service manager's stop), or
    SIGINT to its whole process group (a terminal's Ctrl-C), while A and B replay: the
    workers' replays take it as a stop of their own (their outputs complete up to it and
    marked so, no .tmp file), C and D are not started, no worker is left, and the command
    says each log's line and the count, exit 130, no traceback."""
    import os
    import signal
    import subprocess
    import sys
    import time

    if not sys.platform.startswith("linux"):
        pytest.skip("reads /proc")
    assert run("simulate", "--out", str(tmp_path / "s"), "--steps", "20000", "--quiet")[0] == 0
    logs = [tmp_path / f"{name}.mcap" for name in "abcd"]
    for log in logs:
        log.write_bytes((tmp_path / "s" / "log.mcap").read_bytes())
    rep = subprocess.Popen(
        [sys.executable, "-m", "mfdiag", "replay", *map(str, logs), "--out", str(tmp_path / "o"),
         "--workers", "2", "--quiet"],
        stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(_children(rep.pid)) < 2:
        time.sleep(0.05)
    children = _children(rep.pid)
    assert len(children) >= 2, "the pool did not start"
    while time.monotonic() < deadline and not all(  # the last output file a replay opens
        (tmp_path / "o" / x / "diagnosis.mcap.tmp").exists() for x in "ab"
    ):
        time.sleep(0.05)
    time.sleep(0.2)  # replaying
    if signame == "SIGTERM":
        rep.send_signal(signal.SIGTERM)
    else:
        os.killpg(rep.pid, signal.SIGINT)
    _, err = rep.communicate(timeout=60)
    assert rep.returncode == 130, err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 3, err
    assert lines[-1] == ("mfdiag replay: interrupted: 0 of 4 logs diagnosed completely, 2 cut "
                         "short (their outputs complete up to the stop), 2 not started; rerun "
                         "for those")  # fmt: skip
    for x in "ab":
        m = json.loads((tmp_path / "o" / x / "metrics.json").read_text())
        assert m["stopped_by"] == "interrupted" and m["steps"] < 20000
        assert any(f"{x}.mcap: interrupted after {m['steps']} steps" in line for line in lines)
    assert not list((tmp_path / "o").rglob("*.tmp"))
    assert not (tmp_path / "o" / "c").exists() and not (tmp_path / "o" / "d").exists()
    time.sleep(0.2)
    alive = [c for c in children if os.path.exists(f"/proc/{c}")
             and "zombie" not in Path(f"/proc/{c}/status").read_text().lower()]  # fmt: skip
    assert alive == []


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_stop_during_start_up_is_one_line_and_exit_130(signame: str, tmp_path: Path) -> None:
    """A stop while the command line is still importing (typer, pydantic, numpy: its
    first 0.3 s or so) ends as a stop anywhere else does, one line and exit 130, not with
    a traceback (Ctrl-C) or a death by the signal (SIGTERM, exit 143). It is sent as soon
    as numpy's core library is mapped (/proc/PID/maps), in the middle of those imports."""
    import signal
    import subprocess
    import sys
    import time

    if not sys.platform.startswith("linux"):
        pytest.skip("reads /proc")
    rep = subprocess.Popen(
        [sys.executable, "-m", "mfdiag", "simulate", "--out", str(tmp_path / "s"), "--quiet"],
        stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if "_multiarray_umath" in Path(f"/proc/{rep.pid}/maps").read_text():
            break
        time.sleep(0.001)
    rep.send_signal(getattr(signal, signame))
    _, err = rep.communicate(timeout=60)
    assert rep.returncode == 130, err
    assert err.strip() == "mfdiag: interrupted; rerun the command"


def test_version_and_python_m() -> None:
    """`mfdiag --version` and `python -m mfdiag` (CLI conventions)."""
    import subprocess
    import sys

    from mfdiag import __version__

    got, out, _ = run("--version")
    assert got == 0 and out.strip() == f"mfdiag {__version__}"
    res = subprocess.run([sys.executable, "-m", "mfdiag", "--version"], capture_output=True,
                         text=True, check=False)  # fmt: skip
    assert res.returncode == 0 and res.stdout.strip() == f"mfdiag {__version__}"


@pytest.mark.parametrize("where", ["typer", "before"])
def test_an_interrupt_no_command_caught_is_one_line(where: str) -> None:
    """A Ctrl-C or SIGTERM that lands before a command's own handler (typer ends it with a
    silent exit 130) or before typer runs at all (it had printed a traceback) ends with one
    line and exit 130."""
    import subprocess
    import sys

    code = f"""
import typer
import mfdiag.cli as cli
def stop():
    raise KeyboardInterrupt
if {where!r} == "typer":
    cli.app = typer.Typer()
    cli.app.command()(stop)
else:
    cli.app = stop
cli.main()
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 130
    assert res.stderr.strip() == "mfdiag: interrupted; rerun the command"


@pytest.mark.parametrize(
    ("args", "where"),
    [
        (["tune", "--budget", "2", "--quiet"], "mfdiag.tune.tune"),
        (["tune", "--budget", "2", "--quiet"], "mfdiag.tune.write_outputs"),
        (["reproduce"], "mfdiag.reproduce.reproduce"),
        (["reproduce"], "mfdiag.reproduce.write_figures"),
        (["reproduce", "--tuned"], "mfdiag.reproduce.reproduce_tuned"),
        (["reproduce", "--fair"], "mfdiag.fair.reproduce_fair"),
    ],
)
def test_tune_and_reproduce_say_what_an_interrupt_left(
    args: list[str], where: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C while tuning or reproducing: one line, exit 130, saying that nothing was
    written, or, while writing, that the directory needs a rerun."""

    def stop(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(where, stop)
    got, _, err = run(*args, "--out", str(tmp_path / "o"))
    writing = where.rsplit(".", 1)[1].startswith("write")
    said = f"while writing {tmp_path / 'o'}: rerun for every file" if writing else "nothing written"
    assert got == 130 and err.strip().endswith(f"interrupted; {said}"), err
    assert writing or not (tmp_path / "o").exists()


def test_the_cli_loads_no_heavy_library_until_a_command_needs_it() -> None:
    """`import mfdiag.cli` (every command's start, --help's whole work) loads neither scipy
    (with the first graph), pyarrow, pandas nor numba (with the first LFD monitor)."""
    import subprocess
    import sys

    code = "import sys, mfdiag.cli; print(*sorted(m for m in sys.modules if m in %r))"
    heavy = ("scipy", "pyarrow", "pandas", "numba")
    res = subprocess.run([sys.executable, "-c", code % (heavy,)], capture_output=True,
                         text=True, check=True)  # fmt: skip
    assert res.stdout.split() == []


def test_methods_lists_the_registry() -> None:
    """``mfdiag methods --json``: every registered method with role and parameters, the
    tuning bounds where a parameter is a knob; the choices of --detector come from it."""
    res = CliRunner().invoke(app, ["methods", "--json"])
    assert res.exit_code == 0, res.output
    listing = json.loads(res.output)
    pairs = {(m["name"], m["role"]) for m in listing}
    assert pairs == {
        ("mf-dsmc", "controller"), ("mfac", "controller"), ("mf-dsmo", "detector"),
        ("kf", "detector"), ("lfd", "detector"), ("mf-dfosme", "estimator"),
        ("ref28", "estimator"), ("kf", "estimator"), ("lfd", "estimator"),
        ("mfac-fair", "controller"), ("ref28-local", "estimator"),  # issue 13's fair variants
        ("mf-dsmo-cal", "detector"),  # the threshold ablation
    }  # fmt: skip
    dsmo = next(m for m in listing if m["name"] == "mf-dsmo")
    lam4 = next(p for p in dsmo["params"] if p["name"] == "lam4")
    assert lam4 == {"table": "observer", "name": "lam4", "default": 0.84,
                    "bounds": {"low": 0.001, "high": 2.0, "log": False}}  # fmt: skip
    assert any(p["name"] == "delta0" and "bounds" not in p for p in dsmo["params"])
    dsmc = next(m for m in listing if m["name"] == "mf-dsmc")
    assert {p["name"] for p in dsmc["params"] if "bounds" in p} >= {"lam1", "ppd.nu"}
    assert all(m["equations"] and m["summary"] for m in listing)
    table = CliRunner().invoke(app, ["methods"], env={"TERM": "dumb", "COLUMNS": "200"})
    assert table.exit_code == 0 and "mf-dfosme" in table.output


def test_unknown_method_is_a_usage_error(tmp_path: Path) -> None:
    """The choices are the registry's: a bad one is exit 2 listing them, and --help lists
    them too."""
    from mfdiag.pipeline.registry import names

    res = CliRunner().invoke(app, ["replay", str(tmp_path / "x.mcap"), "--detector", "nope"])
    assert res.exit_code == 2
    assert "'nope' is not one of 'mf-dsmo', 'mf-dsmo-cal', 'kf', 'lfd'" in res.output
    listed = CliRunner().invoke(app, ["replay", "--help"], env={"TERM": "dumb", "COLUMNS": "200"})
    assert f"--detector <{'|'.join(names('detector'))}>" in listed.output
    assert f"--estimator <{'|'.join(names('estimator'))}>" in listed.output
