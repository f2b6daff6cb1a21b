"""Collaboration only helps, in one process: the demo's nodes (real NodeRuntime updates, lists through
the wire codec; gleam_demo.inprocess), with unequal camera gains and one camera that sees no marker."""

from __future__ import annotations

import numpy as np
import pytest

from gleam_demo import demo
from gleam_demo.inprocess import InProcessRoom


@pytest.fixture(scope="module")
def room():
    """Three ball nodes 120 degrees apart (gains 1, (0.6, 0.8, 1.3), (1.5, 1.1, 0.75)); node-1 is blind."""
    r = InProcessRoom(demo.DemoConfig(nodes=3, include_single=False, serve=False), blind=(1,))
    r.run(5)
    yield r
    r.close()


def test_the_blind_node_adopts_the_rooms_colours_and_maps_as_well_as_the_others(room):
    blind = room.nodes["node-1"]
    assert blind._frames_sampled == 0 and blind.gains.reference == "room"
    q = {n: room.quality(n) for n in room.nodes}
    assert q["node-1"]["colour_reference"] == "room"
    for node in ("node-0", "node-1", "node-2"):
        assert q[node]["sh9_irradiance_relative_error"] < 0.04, (node, q[node])
        assert q[node]["psnr_log_db"] > 34.0, (node, q[node])
    # Every node holds one solution: the cameras' gains relative to their geometric mean.
    true = {"node-0": (1.0, 1.0, 1.0), "node-2": (1.5, 1.1, 0.75)}
    geomean = np.exp(np.mean(np.log(list(true.values())), axis=0))
    for rt in room.nodes.values():
        sol = rt.gains.room_dict()["log_gain"]
        assert set(sol) == set(true)
        for cam, g in true.items():
            np.testing.assert_allclose(np.exp(sol[cam]), np.asarray(g) / geomean, rtol=0.01)
    # The blind node's map agrees with node-0's once each is brought to the truth's scale.
    f1 = blind.result.faces / room.nodes["node-1"].feed.source.room_reference_gain(true)
    f0 = room.nodes["node-0"].result.faces
    bright = f0.reshape(-1, 3).sum(1) < np.percentile(f0.reshape(-1, 3).sum(1), 95)  # leave the sun out
    ratio = f1.reshape(-1, 3)[bright].mean(0) / f0.reshape(-1, 3)[bright].mean(0)
    np.testing.assert_allclose(ratio, 1.0, atol=0.03)


def test_when_a_peer_leaves_the_blind_node_goes_on_with_the_other(room):
    room.remove("node-2")
    room.run(4)  # node-2's lists age out (500 ms + one 200 ms interval) and its reports go with it
    blind = room.nodes["node-1"]
    assert blind._selection.node_ids == ("node-0",)
    assert blind.gains.room_dict()["log_gain"] == {"node-0": [0.0, 0.0, 0.0]}  # node-0's camera is the room now
    q = room.quality("node-1")
    assert q["sh9_irradiance_relative_error"] < 0.05 and q["colour_reference"] == "room"
