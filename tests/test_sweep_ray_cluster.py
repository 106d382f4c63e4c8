"""`twin sweep --executor ray` on a real two-node Ray cluster on this machine.

The head and a second node are separate processes started as the README's recipe does
(`ray start --head`, `ray start --address`), one CPU each; the sweep reaches the cluster
through RAY_ADDRESS. The second node is killed, every process of it, while it runs a point:
Ray runs that point again on the head, and the table equals the serial one, every point
once. Each node's processes are found from its own `ray start --block` process (Ray's workers
start their own sessions), and only those are ever signalled.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from twin.sweep import is_timing_column, load_sweep, read_table, run_sweep
from conftest import ROOT
from test_sweep import GT_ONLY_BASE

ray = pytest.importorskip("ray", reason="Ray is the optional extra twin[ray]: pip install 'twin[ray]'")

# A point of ~3 s on two busy cores, nearly all of it building the coarse phantom: no sensor,
# 0.4 s of breathing (test_sweep.GT_ONLY_BASE); its metrics (the true motion) depend on both axes.
SWEEP = """\
[sweep]
name = "cluster"
base = "base.toml"
[sweep.axes]
"breathing.tumor_si_mm" = [10.0, 15.0, 20.0]
[sweep.bounds]
"gt.tumor_si_mm" = { min = 0.0 }
"""
START_S = 60.0
"""Bound on the cluster's start and on the wait for a point on the second node, s (measured on
two cores at load 7: the cluster up 22 s after its start, the first point ~5 s later; the
whole test 43-58 s, 9 s of it the serial sweep)."""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _children() -> dict[int, list[int]]:
    """ppid -> pids of every process on the machine (/proc)."""
    tree: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        with contextlib.suppress(OSError):
            stat = Path(f"/proc/{entry}/stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            tree.setdefault(ppid, []).append(int(entry))
    return tree


def _tree(pid: int) -> list[int]:
    """pid and all its descendants."""
    tree, out, todo = _children(), [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += tree.get(p, [])
    return out


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (a killed child whose parent died too waits, as
    a zombie, for init to reap it)."""
    with contextlib.suppress(OSError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat[stat.rindex(")") + 2] not in "ZX"
    return False


def _title(pid: int) -> str:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    return ""


class Node:
    """One `ray start --block` process (head or worker node) and the ports it was given."""

    def __init__(self, log: Path, *args: str):
        self.node_manager_port = _free_port()
        ports = {"node-manager-port": self.node_manager_port, "object-manager-port": _free_port(),
                 "dashboard-agent-listen-port": _free_port(), "dashboard-agent-grpc-port": _free_port(),
                 "runtime-env-agent-port": _free_port(), "metrics-export-port": _free_port()}
        # PYTHONPATH: the workers import this checkout's twin, as the test process does.
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               "RAY_USAGE_STATS_ENABLED": "0"}
        env.pop("RAY_ADDRESS", None)
        command = [str(Path(sys.executable).with_name("ray")), "start", *args, "--num-cpus=1", "--block",
                   "--disable-usage-stats", "--include-log-monitor=false",
                   "--node-ip-address=127.0.0.1", *(f"--{k}={v}" for k, v in ports.items())]
        self._log = log.open("w")
        self.killed: list[int] = []
        """The pids `kill` signalled (empty before)."""
        self.process = subprocess.Popen(command, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                        start_new_session=True, cwd=log.parent)

    def kill(self) -> None:
        """SIGKILL this node's processes: its `ray start`, raylet, agents and workers. Once:
        after it the `ray start` pid is reaped and may belong to another process."""
        if self.killed:
            return
        self.killed = _tree(self.process.pid)
        for pid in self.killed:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=START_S)
        self._log.close()


class Cluster:
    """A head and a second node, one CPU each, started (not yet waited for); RAY_ADDRESS names the head."""

    def __init__(self, temp: Path, monkeypatch: pytest.MonkeyPatch):
        self.temp = temp
        port = _free_port()
        self.address = f"127.0.0.1:{port}"
        self.head = Node(temp / "head.log", "--head", f"--port={port}", "--include-dashboard=false",
                         f"--temp-dir={temp}")
        self.node = Node(temp / "node.log", f"--address={self.address}", f"--temp-dir={temp}")
        monkeypatch.setenv("RAY_ADDRESS", self.address)

    def wait(self) -> dict[int, str]:
        """Until both nodes are in the cluster; {node manager port: Ray node id}."""
        deadline = time.monotonic() + START_S
        while True:  # the head's GCS is up
            try:
                ray.init(log_to_driver=False, logging_level="warning")
                break
            except ConnectionError:
                if time.monotonic() > deadline or self.head.process.poll() is not None:
                    raise AssertionError(f"the Ray head did not start: {(self.temp / 'head.log').read_text()[-2000:]}")
                time.sleep(0.5)
        try:
            while len(alive := [n for n in ray.nodes() if n["Alive"]]) < 2:
                if time.monotonic() > deadline or self.node.process.poll() is not None:
                    raise AssertionError(f"the second node did not join: {(self.temp / 'node.log').read_text()[-2000:]}")
                time.sleep(0.2)
            assert ray.cluster_resources()["CPU"] == 2.0
            return {n["NodeManagerPort"]: n["NodeID"] for n in alive}
        finally:
            ray.shutdown()  # the sweep connects on its own, through RAY_ADDRESS


@pytest.fixture
def cluster(monkeypatch):
    temp = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))  # short: Ray's socket paths have a length limit
    started = Cluster(temp, monkeypatch)
    try:
        yield started
    finally:
        for n in (started.node, started.head):
            n.kill()
        shutil.rmtree(temp, ignore_errors=True)


def _kill_when_running_a_point(node: Node, killed: dict[str, object], stop: threading.Event) -> None:
    """Kill the node once one of its workers runs a point (process title `ray::point <id>`)."""
    deadline = time.monotonic() + START_S
    while not stop.is_set() and time.monotonic() < deadline:
        for pid in _tree(node.process.pid):
            title = _title(pid)
            if title.startswith("ray::point "):
                killed["point_id"] = title.split()[1]
                node.kill()
                return
        time.sleep(0.05)


def test_two_node_cluster_sweep_survives_losing_a_node(cluster, tmp_path, monkeypatch):
    (tmp_path / "base.toml").write_text(GT_ONLY_BASE)
    (tmp_path / "sweep.toml").write_text(SWEEP)
    sweep = load_sweep(tmp_path / "sweep.toml")
    n_points = len(sweep.points())
    serial = run_sweep(sweep, tmp_path / "serial", executor="serial")  # while the cluster starts
    assert serial.ok == n_points
    ids = cluster.wait()
    head, node = cluster.head, cluster.node

    killed: dict[str, object] = {}
    stop = threading.Event()
    killer = threading.Thread(target=_kill_when_running_a_point, args=(node, killed, stop), daemon=True)
    killer.start()
    try:
        # A relative folder, from the test's working directory, which the nodes do not share:
        # a worker that wrote into it would write into its own working directory instead.
        monkeypatch.chdir(tmp_path)
        summary = run_sweep(sweep, Path("ray"), executor="ray")
    finally:
        stop.set()
        killer.join()
    assert "point_id" in killed, "the second node never ran a point: nothing was killed mid-sweep"
    assert len(node.killed) >= 3 and not [p for p in node.killed if _running(p)]  # ray start, raylet, the worker...

    # Every point finished once, the one lost with the node again on the head.
    assert (summary.executor, summary.workers, summary.ok, summary.failed) == ("ray", 2, n_points, 0)
    lines = [json.loads(line) for line in (tmp_path / "ray" / "results.jsonl").read_text().splitlines()]
    assert sorted(r["point_id"] for r in lines) == sorted(p.point_id for p in sweep.points())
    rows = {r["point_id"]: r for r in read_table(tmp_path / "ray")}
    head_id, node_id = ids[head.node_manager_port], ids[node.node_manager_port]
    assert rows[killed["point_id"]]["node"] == head_id
    assert {r["node"] for r in rows.values()} <= {head_id, node_id}

    # The driver wrote each point's folder from what came back through Ray.
    for point_id, row in rows.items():
        folder = tmp_path / "ray" / row["run_dir"]
        assert (folder / "status").read_text() == "ok\n"
        metrics = json.loads((folder / "metrics.json").read_text())
        assert row["metrics.gt.tumor_si_mm"] == metrics["gt"]["tumor_si_mm"]
        assert {"scenario.toml", "gt.npz", "estimates.npz"} <= {p.name for p in folder.iterdir()}

    # The same table as serial, timing columns (and the node) aside.
    def deterministic(folder: Path) -> list[dict]:
        return [{k: v for k, v in r.items() if not is_timing_column(k)} for r in read_table(folder)]

    assert deterministic(tmp_path / "ray") == deterministic(tmp_path / "serial")
    assert len({r["metrics.gt.tumor_si_mm"] for r in rows.values()}) == n_points  # the points differ
