"""`mfdiag datasets`: grid specs, the batch loop, partitioned output, backends, resume."""

from __future__ import annotations

import dataclasses
import filecmp
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import pytest
from typer.testing import CliRunner

from mfdiag._config import ConfigError
from mfdiag.cli import app
from mfdiag.datasets.faults import Fault
from mfdiag.datasets.generate import generate, info, load_spec, scenario_of, tasks, validate
from mfdiag.datasets.scenario import BatchLoop, Scenario, closed_loop

GRID = """
name = "t"
n_steps = 300
seeds = 2
partition_by = ["fault_kind", "noise_std"]
batch_size = 8
[axes]
fault_kind = ["bias", "stuck", "noise_burst"]
onset = [151]
fault_agent = [0, 2]
noise_std = [0.0, 0.01]
"""


def spec_file(tmp_path: Path, text: str = GRID, name: str = "grid.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def same_tree(a: Path, b: Path) -> bool:
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return files_a == files_b and all(filecmp.cmp(a / f, b / f, shallow=False) for f in files_a)


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("serial")
    generate(load_spec(spec_file(d)), d / "out", workers=1)
    return d / "out"


def test_expansion_and_stable_ids(tmp_path: Path) -> None:
    spec = load_spec(spec_file(tmp_path))
    ps = spec.scenarios()
    assert len(ps) == 3 * 2 * 2 * 2 and len({p["id"] for p in ps}) == len(ps)
    assert ps == load_spec(spec_file(tmp_path)).scenarios(), "ids depend on parameters only"
    one = next(p for p in ps if p["fault_kind"] == "bias" and p["fault_agent"] == 0
               and p["noise_std"] == 0.0 and p["seed"] == 1)  # fmt: skip
    assert one["id"] == PINNED_ID
    assert sum(len(t.params) for t in tasks(spec)) == len(ps)
    assert max(len(t.params) for t in tasks(spec)) == 8


PINNED_ID = "2389324d22385730"


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("colour = 1\n" + GRID, "unknown key 'colour'"),
        (GRID.replace("onset = [151]", "onst = [151]"), "unknown axis 'onst'"),
        (GRID.replace("onset = [151]", "onset = []"), "axis 'onset' is empty"),
        (GRID + "n_agents = [4]\n", "topology='paper', n_agents=4"),
        (GRID.replace("fault_agent = [0, 2]", "fault_agent = [5]"), "fault_agent: 5"),
        (GRID.replace("batch_size = 8", "batch_size = 100000000"), "lower batch_size"),
        (GRID.replace('"noise_burst"]', '"bogus"]'), "fault_kind: unknown 'bogus'"),
        (GRID.replace("onset = [151]", "onset = [400]"), "not before n_steps"),
        (GRID.replace("noise_std = [0.0, 0.01]", "noise_std = [-0.1]"), "axis noise_std"),
        (GRID + "reach = [1.5]\n", "axis reach"),
        (GRID + 'n_agents = ["3"]\n', "axis n_agents: '3' is not a number"),
        (GRID.replace("onset = [151]", 'onset = ["x"]'), "axis onset: 'x' is not a number"),
        (GRID + "magnitude = [true]\n", "axis magnitude: True is not a number"),
    ],
)
def test_bad_specs_are_refused_naming_the_key(tmp_path: Path, text: str, words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("(", r"\(")):
        load_spec(spec_file(tmp_path, text))


def test_dataset_reads_back_with_types_and_matches_single_runs(serial: Path) -> None:
    d = pads.dataset(serial / "data", format="parquet", partitioning="hive")
    assert set(d.schema.names) >= {"scenario_id", "k", "agent", "u", "y", "true_fault",
                                   "faulty", "fault_kind", "noise_std", "fault_kind_part",
                                   "noise_std_part"}  # fmt: skip
    assert str(d.schema.field("noise_std").type) == "double"
    df = pd.read_parquet(serial / "data")
    assert str(df["k"].dtype) == "int32" and str(df["faulty"].dtype) == "bool"
    assert df.groupby("scenario_id").size().eq(300 * 3).all()
    assert not df.duplicated(["scenario_id", "k", "agent"]).any()
    sc = pd.read_parquet(serial / "scenarios.parquet")
    assert len(sc) == 24 and set(sc["status"]) == {"ok"}
    spec = load_spec(Path(serial).parent / "grid.toml")
    for p in spec.scenarios()[:4]:  # each row of the dataset is the single-run simulation
        steps = list(closed_loop(scenario_of(spec, p)))
        rows = df[df.scenario_id == p["id"]].sort_values(["k", "agent"])
        assert np.array_equal(rows["y"].to_numpy(), np.concatenate([s.y for s in steps]))
        assert np.array_equal(
            rows["true_fault"].to_numpy(), np.concatenate([s.fault for s in steps])
        )


def test_batch_rows_equal_the_batch_of_one() -> None:
    base = Scenario.paper()
    kinds = ["paper", "bias", "drift", "intermittent", "noise_burst", "stuck"]
    scs = [dataclasses.replace(base, name=f"s{i}", seed=i % 3, noise_std=0.01 * (i % 2),
                               fault=Fault(kind=kinds[i % 6], agents=(i % 3,)))
           for i in range(12)]  # fmt: skip
    loss = Fault(kind="actuator_loss", entry="actuator", magnitude=0.3)
    scs.append(dataclasses.replace(base, name="a", fault=loss))
    steps = list(BatchLoop(scs))
    for i, sc in enumerate(scs):
        for b, s in zip((st for st in steps), closed_loop(sc), strict=True):
            for f in ("u", "y", "o", "fault", "faulty", "theta"):
                assert np.array_equal(getattr(b, f)[i], getattr(s, f)), (sc.name, f)


def test_diverging_runs_are_recorded_not_written(tmp_path: Path) -> None:
    text = GRID.replace('["bias", "stuck", "noise_burst"]', '["bias"]')
    text += 'topology = ["ring"]\nn_agents = [10]\nreach = [1.0, 0.7]\n'
    spec = load_spec(spec_file(tmp_path, text))
    m = generate(spec, tmp_path / "out")
    sc = pd.read_parquet(tmp_path / "out" / "scenarios.parquet")
    assert set(sc[sc.reach == 1.0]["status"]) == {"diverged"}
    assert set(sc[sc.reach == 0.7]["status"]) == {"ok"} and m["diverged"] == len(sc) // 2
    df = pd.read_parquet(tmp_path / "out" / "data")
    assert set(df["scenario_id"]) == set(sc[sc.status == "ok"]["id"])


def test_process_pool_and_dask_write_the_same_bytes(serial: Path, tmp_path: Path) -> None:
    spec = load_spec(spec_file(tmp_path))
    generate(spec, tmp_path / "pool", workers=2)
    assert same_tree(serial, tmp_path / "pool")
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:  # fmt: skip
        with distributed.Client(cluster) as client:
            generate(spec, tmp_path / "dask", client=client)
    assert same_tree(serial, tmp_path / "dask")


def test_interrupted_run_resumes_to_the_same_dataset(serial: Path, tmp_path: Path) -> None:
    spec = load_spec(spec_file(tmp_path))
    seen = []

    def stop(n: int) -> None:
        seen.append(n)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(spec, tmp_path / "out", on_task=stop)
    assert not (tmp_path / "out" / "manifest.json").exists()
    assert len(list((tmp_path / "out" / "tasks").glob("*.json"))) == 2
    generate(spec, tmp_path / "out")
    assert same_tree(serial, tmp_path / "out")
    changed = spec_file(tmp_path, GRID.replace("seeds = 2", "seeds = 3"), "changed.toml")
    with pytest.raises(ConfigError, match="another spec"):
        generate(load_spec(changed), tmp_path / "out")


def test_killed_process_resumes(serial: Path, tmp_path: Path) -> None:
    """SIGKILL part-way through `mfdiag datasets generate`, then the same command again."""
    spec = spec_file(tmp_path)
    cmd = [sys.executable, "-c", "from mfdiag.cli import main; main()", "datasets", "generate",
           str(spec), "--out", str(tmp_path / "out"), "--workers", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((tmp_path / "out" / "tasks").glob("*.json"))) >= 1:
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    assert subprocess.run(cmd, stderr=subprocess.DEVNULL).returncode == 0
    assert same_tree(serial, tmp_path / "out")


def test_info_validate_and_mcap(serial: Path, tmp_path: Path) -> None:
    s = info(serial)
    assert s["scenarios"] == 24 and s["rows"] == 24 * 900 and s["status"] == {"ok": 24}
    assert validate(serial) == []
    runner = CliRunner()
    res = runner.invoke(app, ["datasets", "info", str(serial), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["files"] == s["files"]
    # a damaged copy fails validation, naming the file
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(serial, bad)
    victim = next((bad / "data").rglob("*.parquet"))
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    res = runner.invoke(app, ["datasets", "validate", str(bad)])
    assert res.exit_code == 4 and "checksum differs" in res.stderr and victim.name in res.stderr
    # --mcap: one log per scenario, which replay reads
    text = GRID.replace("seeds = 2", "seeds = 1")
    small = spec_file(
        tmp_path, text.replace('["bias", "stuck", "noise_burst"]', '["bias"]'), "s.toml"
    )
    res = runner.invoke(app, ["datasets", "generate", str(small), "--out", str(tmp_path / "m"),
                              "--workers", "1", "--mcap"])  # fmt: skip
    assert res.exit_code == 0, res.output
    logs = sorted((tmp_path / "m" / "mcap").glob("*/log.mcap"))
    assert len(logs) == 4
    rep = runner.invoke(app, ["replay", str(logs[0]), "--out", str(tmp_path / "r"), "--json"])
    assert rep.exit_code == 0 and json.loads(rep.stdout)["steps"] == 300
    # --encoding cdr: the same logs as ROS 2 messages, replayed to the same metrics
    from mcap.reader import make_reader

    res = runner.invoke(app, ["datasets", "generate", str(small), "--out", str(tmp_path / "c"),
                              "--workers", "1", "--mcap", "--encoding", "cdr"])  # fmt: skip
    assert res.exit_code == 0, res.output
    cdr = tmp_path / "c" / "mcap" / logs[0].parent.name / "log.mcap"
    with open(cdr, "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
        assert {ch.message_encoding for ch in channels} == {"cdr"}
    rep_cdr = runner.invoke(app, ["replay", str(cdr), "--out", str(tmp_path / "rc"), "--json"])
    assert rep_cdr.exit_code == 0
    got, want = json.loads(rep_cdr.stdout), json.loads(rep.stdout)
    assert got.pop("log") != want.pop("log") and got == want


def test_partition_filters_agree_in_pyarrow_duckdb_and_polars(serial: Path) -> None:
    """The partition axes are typed columns of the rows (noise_std a float); the hive
    directories are text labels KEY_part=VALUE. DuckDB read noise_std=0.01 as the text
    '0.01', so `noise_std = 0` matched both noise levels (4,800 rows instead of 2,400)."""
    duckdb = pytest.importorskip("duckdb")
    pl = pytest.importorskip("polars")
    glob = str(serial / "data" / "**" / "*.parquet")
    want = 12 * 900  # 12 of the 24 scenarios are noise-free, 900 rows each
    d = pads.dataset(serial / "data", format="parquet", partitioning="hive")
    assert d.to_table(filter=pads.field("noise_std") == 0.0).num_rows == want
    sql = f"SELECT count(*), any_value(typeof(noise_std)) FROM read_parquet('{glob}', hive_partitioning = true) WHERE noise_std = 0"  # noqa: E501
    assert duckdb.sql(sql).fetchall() == [(want, "DOUBLE")]
    frame = pl.scan_parquet(glob, hive_partitioning=True)
    assert frame.filter(pl.col("noise_std") == 0).select(pl.len()).collect().item() == want
    kinds = frame.filter(pl.col("fault_kind") == "bias").select(pl.len()).collect().item()
    assert kinds == 8 * 900


def test_resume_reruns_only_missing_or_damaged_tasks(
    serial: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A finished run is not rerun (a full rerun writes the same bytes, so only a count
    can tell); a deleted part, or a damaged marker, reruns its task alone."""
    import shutil

    import mfdiag.datasets.generate as gen

    spec = load_spec(spec_file(tmp_path))
    out = tmp_path / "out"
    shutil.copytree(serial, out)
    calls: list[str] = []
    real = gen.run_task

    def counted(sd: dict, task: gen.Task, o: Path, mcap: bool, encoding: str) -> dict:
        calls.append(task.id)
        return real(sd, task, o, mcap, encoding)

    monkeypatch.setattr(gen, "run_task", counted)
    generate(spec, out)
    assert calls == []
    part = sorted((out / "data").rglob("*.parquet"))[0]
    part.unlink()
    marker = sorted((out / "tasks").glob("*.json"))[-1]
    marker.write_text("{broken")
    generate(spec, out)
    owner = next(m.stem for m in (serial / "tasks").glob("*.json")
                 if str(part.relative_to(out)) in m.read_text())  # fmt: skip
    assert sorted(calls) == sorted({owner, marker.stem})
    assert same_tree(serial, out) and validate(out) == []


def test_damaged_spec_or_manifest_is_one_line(serial: Path, tmp_path: Path) -> None:
    import shutil

    out = tmp_path / "out"
    shutil.copytree(serial, out)
    (out / "spec.json").write_text("{bad")
    runner = CliRunner()
    res = runner.invoke(app, ["datasets", "generate", str(spec_file(tmp_path)), "--out", str(out)])
    assert res.exit_code == 3 and "spec.json" in res.output and "Traceback" not in res.output
    assert any("spec.json" in p for p in validate(out))
    (out / "manifest.json").write_text('{"rows": "many"}')
    res = runner.invoke(app, ["datasets", "info", str(out)])
    assert res.exit_code == 3 and "manifest.json" in res.output


def test_pool_workers_die_with_a_killed_run(tmp_path: Path) -> None:
    """kill -9 of `datasets generate --workers 2`: its pool workers end with it (they went
    on writing files before); the same command then finishes a valid dataset."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PDEATHSIG is Linux's")
    spec = spec_file(tmp_path, GRID.replace("n_steps = 300", "n_steps = 6000"))
    cmd = [sys.executable, "-c", "from mfdiag.cli import main; main()", "datasets", "generate",
           str(spec), "--out", str(tmp_path / "out"), "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    children: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None and len(children) < 2:
        task = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        children = [int(c) for c in task.read_text().split()] if task.exists() else []
        time.sleep(0.05)
    assert len(children) >= 2, "the pool did not start"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{c}").exists() for c in children):
        time.sleep(0.05)
    alive = [c for c in children if Path(f"/proc/{c}").exists()
             and "zombie" not in Path(f"/proc/{c}/status").read_text().lower()]  # fmt: skip
    assert alive == []
    assert subprocess.run(cmd, stderr=subprocess.DEVNULL).returncode == 0
    assert validate(tmp_path / "out") == []


def test_a_stop_ends_the_pool_s_running_jobs_at_once(tmp_path: Path) -> None:
    """SIGTERM sent to the parent alone (a service manager's stop) reaches it as a stop,
    and its pool workers, which never see it, are ended with their jobs rather than
    awaited: jobs of 60 s, the parent out within the 30 s allowed, exit 130, no worker
    left. (`datasets generate` and `diagnose` write a job's files under .tmp names and its
    marker last, so a rerun redoes what was cut short: the resume tests above.)"""
    if not sys.platform.startswith("linux"):
        pytest.skip("reads /proc")
    script = (
        "import sys, time\n"
        "from mfdiag._proc import run_jobs\n"
        "from mfdiag.exits import stop_as_interrupt\n"
        "stop_as_interrupt()\n"
        "try:\n"
        "    for _ in run_jobs(time.sleep, [(60,)] * 3, workers=2):\n"
        "        pass\n"
        "except KeyboardInterrupt:\n"
        "    sys.exit(130)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    children: list[int] = []
    while time.monotonic() < deadline and len(children) < 2:
        task = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        children = [int(c) for c in task.read_text().split()] if task.exists() else []
        time.sleep(0.05)
    assert len(children) >= 2, "the pool did not start"
    time.sleep(0.5)  # the jobs running
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert err == ""
    alive = [c for c in children if Path(f"/proc/{c}").exists()
             and "zombie" not in Path(f"/proc/{c}/status").read_text().lower()]  # fmt: skip
    assert alive == []
