"""The declared dependency floors are the ones CI tests (docs/design.md#D22).

``pyproject.toml`` states the oldest version of each run-time dependency it accepts;
``.ci/floor.txt`` pins exactly those, and ``.ci/run`` runs the default suite on them in a fresh
virtual environment. If the two drift apart, the floor users are promised is no longer the
floor CI runs.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ("jax", "numpy", "optax", "matplotlib")


def _declared_floors() -> dict[str, str]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    floors = {}
    for spec in deps:
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9][0-9.]*)", spec.replace(" ", ""))
        assert m, f"run-time dependency {spec!r} is not of the form name>=version"
        floors[m.group(1).lower()] = m.group(2)
    return floors


def _ci_pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / ".ci" / "floor.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[name.strip().lower()] = version.strip()
    return pins


def test_every_run_time_dependency_has_a_floor_that_ci_pins():
    floors, pins = _declared_floors(), _ci_pins()
    assert sorted(floors) == sorted(RUNTIME)
    assert {name: pins.get(name) for name in floors} == floors
    # jax and jaxlib are released together; the floor run needs the matching jaxlib
    assert pins["jaxlib"] == pins["jax"]
    assert sorted(pins) == sorted((*RUNTIME, "jaxlib"))


def test_ci_runs_the_default_suite_on_the_floors():
    run = (ROOT / ".ci" / "run").read_text()
    assert re.search(r'pip install [^\n]*-e "\.\[test\]" -c \.ci/floor\.txt', run)
    floor_part = run[run.index("-c .ci/floor.txt"):]
    assert re.search(r'"\$floor_env/bin/python" -m pytest -q\s*$', floor_part)
