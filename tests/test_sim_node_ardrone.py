"""Interop with an independent client: npm `ar-drone` 0.3.3 flies the simulator server.

node ar-drone shares one `port` option between its sockets, so the test hands it
its own UdpControl / UdpNavdataStream objects (public API) pointed at the
simulator's ephemeral ports. Skips, with the reason, when node/npm or the network
is unavailable."""

import json
import shutil
import subprocess
import textwrap
import threading

import pytest

from dronehold.config import Settings
from dronehold.sim.core import SimDrone
from dronehold.sim.scene import Scene
from dronehold.sim.server import SimServer

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

FLY_JS = textwrap.dedent("""
    const arDrone = require('ar-drone');
    const [atPort, navPort] = process.argv.slice(2).map(Number);
    const opts = {ip: '127.0.0.1'};
    opts.udpControl = new arDrone.Client.UdpControl({ip: '127.0.0.1', port: atPort});
    opts.udpNavdataStream = new arDrone.Client.UdpNavdataStream({ip: '127.0.0.1', port: navPort});
    const client = arDrone.createClient(opts);
    const log = (o) => console.log(JSON.stringify(o));
    let maxVx = 0, phase = 'start';
    client.on('navdata', (nd) => {
      if (nd.demo && phase === 'front') maxVx = Math.max(maxVx, nd.demo.xVelocity);
    });
    client.config('general:navdata_demo', 'TRUE');
    setTimeout(() => { log({event: 'timeout', phase}); process.exit(2); }, 40000);
    client.takeoff(() => {
      log({event: 'hovering'});
      phase = 'front';
      client.front(0.3);
      setTimeout(() => {
        phase = 'stop';
        client.stop();
        log({event: 'front_done', max_vx_mm_s: maxVx});
        setTimeout(() => client.land(() => { log({event: 'landed'}); process.exit(0); }), 1500);
      }, 1000);
    });
""")


@pytest.fixture(scope="module")
def node_ardrone(tmp_path_factory):
    if not shutil.which("node") or not shutil.which("npm"):
        pytest.skip("node/npm not installed: cannot run the npm ar-drone interop test")
    d = tmp_path_factory.mktemp("node_ardrone")
    try:
        r = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "ar-drone@0.3.3"], cwd=d,
                           capture_output=True, text=True, timeout=180)
    except subprocess.TimeoutExpired:
        pytest.skip("npm install ar-drone@0.3.3 timed out (no network?)")
    if r.returncode != 0 or not (d / "node_modules" / "ar-drone").is_dir():
        pytest.skip(f"npm install ar-drone@0.3.3 failed (no network?): {r.stderr.strip()[-300:]}")
    (d / "fly.js").write_text(FLY_JS)
    return d


@pytest.mark.slow
def test_node_ar_drone_flies_the_simulator(node_ardrone):
    scene = Scene(light=0.6)
    scene.add_room((8.0, 8.0, 3.0), floor={"type": "wood", "scale_m": 0.2, "contrast": 0.6})
    drone = SimDrone(scene, Settings(), seed=2, video=False)
    server = SimServer(drone, at_port=0, navdata_port=0, video_port=0, control_port=0, truth_hz=50)
    positions = []

    def run():
        while not stop.is_set():
            server.serve(0.05)
            tr = drone.truth()
            positions.append((tr.t, tr.position_m.copy(), tr.ctrl_state >> 16))

    stop = threading.Event()
    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        r = subprocess.run(["node", "fly.js", str(server.ports["at"]), str(server.ports["navdata"])],
                           cwd=node_ardrone, capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        th.join(5)
        server.close()
    events = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    names = [e["event"] for e in events]
    assert names == ["hovering", "front_done", "landed"], (r.stdout, r.stderr[-500:])
    front = next(e for e in events if e["event"] == "front_done")
    assert front["max_vx_mm_s"] > 150          # navdata demo velocity shows the forward motion
    hover_y = [p[1] for t, p, st in positions if st == 4]
    assert hover_y
    assert positions[-1][1][1] - hover_y[0] > 0.25      # truth moved forward (+y) by the front(0.3) second
    assert positions[-1][2] == 2 and positions[-1][1][2] == 0.0
    assert drone.counters.bad_datagrams == 0 and drone.counters.bad_commands == 0
