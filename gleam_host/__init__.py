"""gleam-host: the relay that shares sample lists between the nodes of each target.

`gleam_host.relay` is the sans-IO state machine (membership, routing, replay, queues, stats),
`gleam_host.server` its asyncio/ZeroMQ ROUTER shell, `gleam_host.keys` the CurveZMQ authenticator,
`gleam_host.advertise` the mDNS/DNS-SD advertisement, `gleam_host.dashboard` and
`gleam_host.metrics` the ``--serve`` page and ``/metrics``, and `gleam_host.cli` the `gleam-host`
command. It imports nothing from gleam_node: what both need is in gleam_common and protocol.
"""
