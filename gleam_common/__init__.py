"""What gleam-host and gleam-node share, in one home both import (neither imports the other's
internals): serving an aiohttp app and its /metrics (`gleam_common.http`), draining a ZeroMQ
socket monitor (`gleam_common.zmq_monitor`) and the CurveZMQ key files (`gleam_common.keys`).

Light on purpose: no numpy, no mapping, nothing of the node's pipeline; it imports neither
gleam_host nor gleam_node.
"""
