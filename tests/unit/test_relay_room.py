"""The bench's in-process relay room (gleam_demo.inprocess.RelayRoom): a node that publishes no
lists (its camera blind) stays in the host's room, as a real node's heartbeats keep it there."""

from __future__ import annotations

from gleam_demo.inprocess import RelayRoom


def test_a_node_that_sends_no_lists_stays_joined_past_the_heartbeat_timeout():
    room = RelayRoom("select", 0.0)
    for node in ("node-0", "node-1"):
        room.join(node, target_id="t", downlink_bytes_per_s=64000, max_age_ms=500)
    timeout_s = room.relay.config.heartbeat_timeout_ms / 1000.0
    room.pump(2.0 * timeout_s)  # neither node published a list
    assert set(room.relay.members("t")) == {"node-0", "node-1"}
