"""The newcomer's path: README → docs/quickstart.md, every `shell` block run in order, as written.

The commands come out of the markdown, so the docs cannot drift from what is tested. The only
changes made to them: the daemon's zenoh port (7450 in the docs) becomes a free port, and the test
stops a background daemon if a step fails. ``make demo`` / ``make test`` themselves are not run
(they would reinstall into the shared venv); the test checks that they are the README's commands
and that ``make demo`` is ``make setup`` + ``calsvc demo``, then runs the installed ``calsvc``.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from calsvc.config import parse_config

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)


def blocks(path: Path, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(path.read_text()) if lang == language]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_readme_quickstart_is_the_makefile() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "make demo" in readme and "make test" in readme and "docs/quickstart.md" in readme
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^demo: setup\n\t\$\(BIN\)/calsvc demo$", makefile, re.M)
    assert re.search(r"^test: setup.*\n(\t.*\n)*\t\$\(BIN\)/pytest", makefile, re.M)
    first = blocks(DOCS / "quickstart.md", "sh")[0]
    assert "make demo" in first and "make test" in first


def test_the_quickstart_walk(tmp_path: Path) -> None:
    steps = blocks(DOCS / "quickstart.md", "shell")
    assert len(steps) == 3, "quickstart.md: the demo, the CSV identification and the CLI campaign"
    port = str(_free_port())
    script = ["set -euo pipefail", "trap 'kill $(jobs -p) 2>/dev/null || true' EXIT"]
    for i, step in enumerate(steps, start=1):
        script += [f"echo '=== step {i}' >&2", step.replace("7450", port)]
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
               COLUMNS="120")
    done = subprocess.run(["bash", "-c", "\n".join(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=280, check=False)
    assert done.returncode == 0, f"stdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-3000:]}"
    out = done.stdout
    # 1. the demo and its report
    assert "motta: paper vs calsvc" in out and "after, measured (compensated moves" in out
    demo_result = next((tmp_path / "demo-state" / "results" / "motta").iterdir())
    assert (demo_result / "report.html").is_file() and len(list(demo_result.glob("report-*.png"))) == 7
    assert (demo_result / "report-verification.png").is_file()  # the measured "after" beside the prediction
    assert "per-pose errors: errors.csv in the result directory" in out
    html = (demo_result / "report.html").read_text()
    assert "central-1" not in html or "Error over the workspace" in html
    # 2. identification from the exported CSV, and its report
    mine = tmp_path / "my-result"
    assert {p.name for p in mine.iterdir()} >= {"cell.urdf", "robot.urdf", "report.json", "report.html"}
    assert (mine / "errors.csv").is_file() and out.count("report: ") == 3
    # 3. the campaign on the emulators from the CLI, and its report
    sim_result = next((tmp_path / "sim-state" / "results" / "motta").iterdir())
    assert (sim_result / "report.html").is_file() and (sim_result / "report.json").is_file()
    assert re.search(r"campaign motta-\w+: done", out)


@pytest.mark.parametrize("guide", ["motta", "irb120", "ensta", "scraggs"])
def test_guide_configs_are_valid(guide: str, tmp_path: Path) -> None:
    """Every TOML block of a guide is a daemon configuration the installed plugins accept."""
    path = DOCS / "guides" / f"{guide}.md"
    configs = blocks(path, "toml")
    assert configs, f"{path.name} shows no configuration"
    for text in configs:
        parse_config(tomllib.loads(text), f"{path.name} block")


@pytest.mark.parametrize("page", ["index.md", "quickstart.md", "guides/motta.md", "guides/irb120.md",
                                  "guides/ensta.md", "guides/scraggs.md"])
def test_links_resolve(page: str) -> None:
    path = DOCS / page
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
        if "://" in target:
            continue
        assert (path.parent / target).exists(), f"{page}: dead link {target}"


def test_api_reference_is_generated_from_the_published_schemas() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_api_reference", DOCS / "gen_api_reference.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    schemas = gen.load()
    assert len(schemas) >= 15
    text = gen.render(schemas)
    assert (DOCS / "api-reference.md").read_text() == text, "run: python docs/gen_api_reference.py"
    for name in schemas:
        assert f"### {name}\n" in text
    headings = {h.lower() for h in re.findall(r"^### (\w+)$", text, re.M)}
    for ref in set(re.findall(r"\]\(#([a-z0-9]+)\)", text)):
        assert ref in headings, f"dangling type link #{ref}"
