"""The distribution's name and what points to it (issue 26: `pip install 'gleam[embree]'` named an
unrelated PyPI project), and CI running the README's two Quick-start commands as written."""

from __future__ import annotations

import pathlib
import re
import subprocess
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_the_distribution_has_a_name_of_its_own_and_every_hint_uses_it():
    from gleam_node import kernel_cache
    from gleam_node.sampling import raycast

    name = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["name"]
    assert name == "gleam-light"  # "gleam" on PyPI is another project; this one was free
    assert kernel_cache.CACHE_NAME == name
    assert '".[embree]"' in raycast.EMBREE_HINT and name in raycast.EMBREE_HINT
    for path in ("README.md", "Dockerfile", "gleam_node/sampling/raycast.py"):
        text = (ROOT / path).read_text(encoding="utf-8")
        assert not re.search(r"gleam\[embree\]", text), f"{path} names the PyPI project gleam"
    assert f"`{name}`" in (ROOT / "README.md").read_text(encoding="utf-8")


def test_ci_checks_that_it_runs_the_readmes_two_quick_start_commands():
    """.ci/run stops (exit 2) before installing anything if the README's commands are not its own."""
    script = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    quick = readme.split("## Quick start", 1)[1]
    blocks = re.findall(r"```bash\n(.*?)\n", quick)[:2]
    assert blocks == [
        "python3 -m pip install . && gleam-demo",
        'python3 -m pip install -e ".[test]" && python3 -m pytest',
    ]
    assert f"demo_command='{blocks[0]}'" in script and f"test_command='{blocks[1]}'" in script
    # The demo's command runs before the test command, in the same venv.
    assert script.index("python3 -m pip install . && gleam-demo)") < script.index(
        'python3 -m pip install -e ".[test]" && python3 -m pytest\n'
    )
    assert subprocess.run(["bash", "-n", str(ROOT / ".ci" / "run")], capture_output=True).returncode == 0
