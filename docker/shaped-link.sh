#!/bin/sh
# Entry point of the node containers: optionally shape this container's link with tc, in both
# directions, then run the command given (e.g. `gleam-node run ...`) in place of this shell.
#   GLEAM_LINK_RATE    rate of each direction for tc's tbf, e.g. 512kbit or 64kbps (tc units); empty = unshaped
#   GLEAM_LINK_DELAY   extra delay of each direction for netem, e.g. 20ms (the round trip gains twice it); empty = none
#   GLEAM_LINK_DEV     interface (default eth0)
# Egress is shaped on the interface itself; ingress is redirected to an ifb device and shaped on
# its egress (tc can only queue outgoing traffic). Shaping needs `cap_add: [NET_ADMIN]` and, for the
# ingress half, the ifb module in the Docker host's kernel; when a step fails we print which one and
# why, and stop with exit 2 rather than run on an unshaped link.
set -u
dev="${GLEAM_LINK_DEV:-eth0}"
rate="${GLEAM_LINK_RATE:-}"
delay="${GLEAM_LINK_DELAY:-}"
ifb="gleamifb0"

fail() {
  echo "gleam-shaped-link: $*" >&2
  exit 2
}

# run WHAT CMD...: run a command, or stop naming what could not be done and the command's own error.
run() {
  what="$1"
  shift
  if ! out=$("$@" 2>&1); then
    fail "cannot $what ($*: ${out:-failed}); shaping needs cap_add: [NET_ADMIN] and the qdisc in the host's kernel"
  fi
}

# shape DEV: netem delay (optional) then tbf rate (optional) as DEV's root qdisc.
shape() {
  if [ -n "$delay" ]; then
    run "add the delay on $1" tc qdisc replace dev "$1" root handle 1: netem delay "$delay"
    parent="parent 1:1 handle 10:"
  else
    parent="root"
  fi
  if [ -n "$rate" ]; then
    # burst 16 kB: 0.25 s of traffic at 512 kbit/s (2 ms at 64 Mbit/s), so a short burst of lists
    # passes at once and the long-run rate holds; latency bounds the tbf queue.
    # shellcheck disable=SC2086
    run "limit the rate on $1" tc qdisc replace dev "$1" $parent tbf rate "$rate" burst 16kb latency 400ms
  fi
}

if [ -n "$rate" ] || [ -n "$delay" ]; then
  command -v tc >/dev/null 2>&1 || fail "GLEAM_LINK_RATE/GLEAM_LINK_DELAY set but tc is not installed"
  command -v ip >/dev/null 2>&1 || fail "GLEAM_LINK_RATE/GLEAM_LINK_DELAY set but ip (iproute2) is not installed"
  ip link show "$dev" >/dev/null 2>&1 || fail "no interface $dev (set GLEAM_LINK_DEV)"
  shape "$dev"  # uplink
  if ! ip link show "$ifb" >/dev/null 2>&1; then
    if ! out=$(ip link add "$ifb" type ifb 2>&1); then
      fail "cannot create the ifb device that shapes the downlink ($out): run 'modprobe ifb' on the Docker host"
    fi
  fi
  run "bring $ifb up" ip link set "$ifb" up
  run "add an ingress qdisc on $dev" tc qdisc replace dev "$dev" handle ffff: ingress
  run "redirect $dev's ingress to $ifb" tc filter replace dev "$dev" parent ffff: protocol all prio 1 u32 \
    match u32 0 0 action mirred egress redirect dev "$ifb"
  shape "$ifb"  # downlink
  echo "gleam-shaped-link: $dev both directions rate=${rate:-unshaped} delay=${delay:-0} each way" >&2
fi
if [ "$#" -eq 0 ]; then
  fail "no command given"
fi
exec "$@"
