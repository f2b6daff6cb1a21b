"""docker-compose.yml, the Dockerfile and the node entry point, checked without a Docker engine.

Every service's command must parse with the real argparse parsers of gleam-host and gleam-node, every
variable it interpolates must have a default (so `docker compose up` works with no .env file), and
what the Dockerfile copies must exist and not be excluded by .dockerignore.
"""

from __future__ import annotations

import fnmatch
import re
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML is in the [test] extra")

from gleam_host import cli as host_cli  # noqa: E402
from gleam_node import cli as node_cli  # noqa: E402
from gleam_node.synthetic import SyntheticConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"

# ${NAME}, ${NAME:-default}, ${NAME-default}, ${NAME:?err}, $NAME (compose's interpolation syntax).
_VAR = re.compile(
    r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?])?(?P<arg>[^}]*)\}|\$(?P<bare>[A-Za-z_][A-Za-z0-9_]*)"
)


def interpolate(value, env: dict[str, str]):
    """Compose's variable substitution (unset or empty + ':-' -> default) on every string in value."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m["bare"]:
            raise AssertionError(f"bare ${m['bare']} in {value!r}: use ${{{m['bare']}:-default}}")
        name, op, arg = m["name"], m["op"], m["arg"]
        current = env.get(name)
        if op == ":-":
            return current if current else arg
        if op == "-":
            return arg if current is None else current
        if current is None:
            raise AssertionError(f"${{{name}}} in {value!r} has no default and is not set")
        return current

    return _VAR.sub(sub, value.replace("$$", "\0")).replace("\0", "$")


def load_compose(env: dict[str, str] | None = None) -> dict:
    doc = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), "compose file needs services"
    return interpolate(doc, env or {})


def parse_command(service: str, command: list[str]):
    """(program, parsed args) of a service's command, through the CLIs' own argparse parsers.

    gleam-node's flags also go through ``build_config`` (policy names, rates, node ids are checked
    there), exactly as ``gleam-node run`` does before it starts.
    """
    assert isinstance(command, list) and command, f"{service}: command must be a non-empty list"
    program, args = command[0], [str(a) for a in command[1:]]
    assert program in ("gleam-host", "gleam-node"), f"{service}: command runs {program!r}, not gleam-host or gleam-node"
    try:
        if program == "gleam-host":
            assert not args or args[0] != "keygen", f"{service}: keygen is not a service"
            return program, host_cli._run_parser().parse_args(args)
        if args and args[0] == "run":
            args = args[1:]
        parsed = node_cli._run_parser().parse_args(args)
        node_cli.build_config(parsed)
        return program, parsed
    except SystemExit as exc:  # argparse's way of saying the invocation is invalid
        raise AssertionError(f"{service}: `{' '.join(command)}` is not a valid invocation (exit {exc.code})") from None
    except Exception as exc:  # gleam-node's parser and build_config raise instead of exiting
        raise AssertionError(f"{service}: `{' '.join(command)}` is not a valid invocation: {exc}") from None


def test_every_variable_has_a_default_and_is_documented():
    text = COMPOSE.read_text(encoding="utf-8")
    names = {m["name"] or m["bare"] for m in _VAR.finditer(text)}
    assert names, "expected the compose file to be configurable through environment variables"
    header = "\n".join(line for line in text.splitlines() if line.lstrip().startswith("#"))
    for name in names:
        assert re.search(rf"\$\{{{name}:-[^}}]*\}}", text), f"${{{name}}} needs a default (:-)"
        assert name in header, f"{name} is not documented in the compose file's header comment"
    load_compose({})  # raises on any variable without a default


@pytest.mark.parametrize(
    "env",
    [{}, {"GLEAM_POLICY": "freshness-6", "GLEAM_BANDWIDTH": "512kbit/s", "GLEAM_LOG_LEVEL": "DEBUG"}],
    ids=["defaults", "overridden"],
)
def test_every_service_command_is_a_valid_cli_invocation(env):
    services = load_compose(env)["services"]
    programs = {}
    for name, service in services.items():
        programs[name], _ = parse_command(name, service.get("command"))
    assert list(programs.values()).count("gleam-host") == 1
    assert list(programs.values()).count("gleam-node") >= 3


def test_nodes_reach_the_host_and_differ_in_azimuth_and_id():
    services = load_compose()["services"]
    host_name = next(n for n, s in services.items() if s["command"][0] == "gleam-host")
    _, host_args = parse_command(host_name, services[host_name]["command"])
    bind = host_args.bind
    assert bind.startswith("tcp://0.0.0.0:"), f"the host must listen on every interface in its container, got {bind}"
    port = bind.rsplit(":", 1)[1]
    assert any(str(p).endswith(f":{port}") for p in services[host_name].get("ports", [])), "host port not published"
    azimuths, ids, outs = set(), set(), set()
    for name, service in services.items():
        if name == host_name:
            continue
        _, args = parse_command(name, service["command"])
        assert args.host == f"tcp://{host_name}:{port}", f"{name} connects to {args.host}"
        assert host_name in service.get("depends_on", []), f"{name} must depend on {host_name}"
        camera = args.camera
        assert camera.startswith("synthetic:"), f"{name}: expected a synthetic camera, got {camera}"
        options = SyntheticConfig.from_options(camera.split(":", 1)[1])  # the node's own parser
        azimuths.add(options.azimuth_deg % 360.0)
        ids.add(args.node_id)
        outs.add(args.out)
        volumes = service.get("volumes", [])
        assert any(str(args.out).startswith(v.split(":")[1]) for v in volumes), f"{name}: --out is not on a volume"
    count = len(services) - 1
    assert len(azimuths) == len(ids) == len(outs) == count


def test_nodes_have_the_demos_cameras():
    """Issue 26: the compose nodes ran HDR synthetic cameras while gleam-demo's are 8-bit, bracketed,
    each at its own exposure and gain (gleam_demo.cameras): node k here is the demo's node k."""
    from gleam_demo.cameras import node_camera

    services = load_compose()["services"]
    nodes = sorted(
        (n for n, s in services.items() if s["command"][0] == "gleam-node"),
        key=lambda n: (
            SyntheticConfig.from_options(
                parse_command(n, services[n]["command"])[1].camera.split(":", 1)[1]
            ).azimuth_deg
        ),
    )
    for k, name in enumerate(nodes):
        command = [str(a) for a in services[name]["command"]]
        _, args = parse_command(name, command)
        demo = node_camera(k, "")
        options = [o for o in args.camera.split(":", 1)[1].split(",") if not o.startswith("azimuth=")]
        assert options == list(demo.options), (name, options, demo.options)
        flags = command[command.index(demo.argv[0]) :]
        assert flags[: len(demo.argv)] == list(demo.argv), (name, flags, demo.argv)


def test_depends_on_names_existing_services_without_cycles():
    services = load_compose()["services"]
    graph = {}
    for name, service in services.items():
        deps = service.get("depends_on", [])
        deps = list(deps) if isinstance(deps, (list, dict)) else [deps]
        for dep in deps:
            assert dep in services, f"{name} depends on unknown service {dep!r}"
        graph[name] = deps
    state: dict[str, int] = {}

    def visit(n: str) -> None:
        assert state.get(n) != 1, f"depends_on cycle through {n}"
        if state.get(n) == 2:
            return
        state[n] = 1
        for d in graph[n]:
            visit(d)
        state[n] = 2

    for n in graph:
        visit(n)


def _dockerignore_patterns() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text(encoding="utf-8").splitlines()
    return [line.strip() for line in lines if line.strip() and not line.strip().startswith("#")]


def test_dockerfile_builds_from_python_slim_and_copies_only_what_exists():
    text = DOCKERFILE.read_text(encoding="utf-8")
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    assert re.search(r"pip install[^\n]* \"?\.", text), "the image must pip install the project"
    patterns = _dockerignore_patterns()
    copies = re.findall(r"^COPY\s+(.+)$", text, re.M)
    assert copies
    for line in copies:
        *sources, _dest = line.split()
        for src in sources:
            assert (ROOT / src).exists(), f"Dockerfile copies {src}, which does not exist"
            for pattern in patterns:
                assert not fnmatch.fnmatch(src, pattern), f"{src} is excluded by .dockerignore ({pattern})"
    services = load_compose()["services"]
    for name, service in services.items():
        build = service.get("build")
        if build is not None:
            context = build if isinstance(build, str) else build.get("context", ".")
            assert (ROOT / context / "Dockerfile").is_file(), f"{name}: no Dockerfile in {context}"
        entry = service.get("entrypoint")
        if entry:
            assert f"/usr/local/bin/{entry[0]}" in text, (
                f"{name}: entrypoint {entry[0]} is not installed by the Dockerfile"
            )
    # Every top-level package pyproject lists (the wheel fails without it) is copied in.
    import tomllib

    packages = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["packages"]
    for package in sorted({p.split(".")[0] for p in packages}) + ["pyproject.toml", "README.md"]:
        assert any(package in c.split()[:-1] for c in copies), f"Dockerfile does not copy {package}"


def test_the_image_is_built_once_and_reused():
    services = load_compose()["services"]
    builders = [name for name, s in services.items() if "build" in s]
    assert builders == ["host"], builders
    images = {s.get("image") for s in services.values()}
    assert len(images) == 1 and None not in images, images
    # Never pulled: a registry image of the same name would silently replace ours.
    assert services["host"].get("pull_policy") == "build"
    assert all(s.get("pull_policy") == "never" for name, s in services.items() if name != "host")
