"""The Ray backend across two nodes: a Ray head and a second Ray node started on this machine as
separate processes (``ray start --head``, ``ray start --address ...``, loopback only, 1 CPU each, one token),
the quick experiment run across both by ``python -m eval paper --quick --backend ray --address``,
and its numbers equal to the local backend's to the bit (timing columns aside). Both nodes are
stopped whatever happens: each ``ray start --block`` runs in a session of its own, and whatever is
left of that session (its GCS, raylet, agents and workers) is ended by process id."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import pandas as pd
import pytest

from helpers import ROOT, SUBPROCESS_ENV, metrics_table

#: both on the loopback interface (127.0.0.0/8), neither 127.0.0.1: Ray replaces that address (and
#: "localhost") by the machine's outward one wherever a node or driver reads it
#: (ray._private.services.resolve_ip_for_localhost), so a node told to join 127.0.0.1 would look
#: for the head on another interface; any other loopback address is kept as given
HEAD_IP, NODE_IP = "127.0.0.2", "127.0.0.3"
#: Ray's token authentication (on by default): every node and driver of the cluster holds the same
#: token, here a fresh one of this test's in the environment (never written to ~/.ray)
TOKEN = {"RAY_AUTH_TOKEN": secrets.token_hex(32)}
DRIVER_ENV = {**SUBPROCESS_ENV, **TOKEN}


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((HEAD_IP, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _session_members(sid: int) -> list[int]:
    """Process ids whose session id is ``sid`` (a ``ray start`` of this test and what it spawned)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[3]) == sid:  # field 6 of stat: the session id
            pids.append(int(entry))
    return pids


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the ``ray start --block`` (it stops its node's processes), then SIGKILL to every
    process still in its session."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
    deadline = time.monotonic() + 10
    while True:
        left = [pid for pid in _session_members(proc.pid) if pid != os.getpid()]
        if not left:
            break
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL if time.monotonic() > deadline - 5 else signal.SIGTERM)
            except ProcessLookupError:
                pass
        if time.monotonic() > deadline:
            break
        time.sleep(0.5)
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


def _ray_start(ip: str, args: list[str], temp_dir: str, log) -> subprocess.Popen:
    ray = shutil.which("ray", path=os.path.dirname(sys.executable)) or shutil.which("ray")
    assert ray, "the ray command is not installed"
    ports = _free_ports(8)
    cmd = [ray, "start", "--block", "--node-ip-address", ip, "--num-cpus", "1", "--disable-usage-stats",
           "--node-manager-port", str(ports[0]), "--object-manager-port", str(ports[1]),
           "--dashboard-agent-listen-port", str(ports[2]), "--dashboard-agent-grpc-port", str(ports[3]),
           "--metrics-export-port", str(ports[4]), "--runtime-env-agent-port", str(ports[5]),
           "--min-worker-port", "0", "--max-worker-port", "0", "--object-store-memory", str(200 * 2**20), *args]
    env = {**SUBPROCESS_ENV, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
           "RAY_TMPDIR": temp_dir, **TOKEN}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


NODES = r"""
import json, sys, ray
ray.init(address=sys.argv[1], log_to_driver=False)
print("NODES " + json.dumps([{"alive": n["Alive"], "ip": n["NodeManagerAddress"], "cpus": n["Resources"].get("CPU", 0),
                             "cluster_cpus": ray.cluster_resources().get("CPU", 0)} for n in ray.nodes()]))
"""


def _nodes(address: str) -> list[dict]:
    try:
        proc = subprocess.run([sys.executable, "-c", NODES, address], cwd=ROOT, env=DRIVER_ENV, capture_output=True,
                              text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return []
    lines = [line for line in proc.stdout.splitlines() if line.startswith("NODES ")]
    return json.loads(lines[-1][6:]) if proc.returncode == 0 and lines else []


@pytest.mark.slow
def test_quick_experiment_across_two_ray_nodes_equals_the_local_run(quick, tmp_path):
    pytest.importorskip("ray")
    temp_dir = tempfile.mkdtemp(prefix="qr", dir="/tmp")  # short: Ray's socket paths live under it
    port, client_port = _free_ports(2)
    address = f"{HEAD_IP}:{port}"
    nodes: list[subprocess.Popen] = []
    with open(tmp_path / "ray-head.log", "w") as head_log, open(tmp_path / "ray-node.log", "w") as node_log:
        try:
            nodes.append(_ray_start(HEAD_IP, ["--head", "--port", str(port), "--ray-client-server-port", str(client_port),
                                              "--include-dashboard", "false", "--temp-dir", temp_dir], temp_dir, head_log))
            deadline = time.monotonic() + 120
            while not _nodes(address):
                assert nodes[0].poll() is None, f"the head exited: {(tmp_path / 'ray-head.log').read_text()[-3000:]}"
                assert time.monotonic() < deadline, "the head did not come up"
                time.sleep(2)
            nodes.append(_ray_start(NODE_IP, ["--address", address], temp_dir, node_log))
            while True:
                alive = [n for n in _nodes(address) if n["alive"]]
                if len(alive) == 2:
                    break
                assert nodes[1].poll() is None, f"the second node exited: {(tmp_path / 'ray-node.log').read_text()[-3000:]}"
                assert time.monotonic() < deadline, f"the second node did not join: {alive}"
                time.sleep(2)
            assert [n["cpus"] for n in alive] == [1.0, 1.0] and {n["ip"] for n in alive} == {HEAD_IP, NODE_IP}
            assert alive[0]["cluster_cpus"] == 2.0  # Ray's resource view: both nodes' CPUs
            out = tmp_path / "results"
            proc = subprocess.run([sys.executable, "-m", "eval", "paper", "--quick", "--out", str(out), "--backend", "ray",
                                   "--address", address, "--no-progress"], cwd=ROOT, env=DRIVER_ENV, capture_output=True,
                                  text=True, timeout=1500)
            assert proc.returncode == 0, f"the sweep failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        finally:
            for proc in reversed(nodes):
                _stop(proc)
            shutil.rmtree(temp_dir, ignore_errors=True)
    assert all(not _session_members(proc.pid) for proc in nodes), "a Ray process outlived the test"
    pd.testing.assert_frame_equal(metrics_table(out), metrics_table(quick))  # the local run's numbers, to the bit
