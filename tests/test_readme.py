"""The README's "Planner as a library" example runs as printed and prints what it says."""

import contextlib
import io
import os
import re

README = os.path.join(os.path.dirname(__file__), "..", "README.md")


def _planner_example() -> str:
    with open(README, encoding="utf-8") as f:
        text = f.read()
    match = re.search(r"## Planner as a library.*?```python\n(.*?)```", text, re.S)
    assert match, "README.md has no python block under '## Planner as a library'"
    return match.group(1)


def test_readme_planner_example_runs_and_prints_the_documented_shapes():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_planner_example(), "README.md", "exec"), {"__name__": "readme"})
    single, batched = out.getvalue().strip().splitlines()
    # "(2, 3) [k0 k1]": one team's actions, then the MPPI iterations each agent used (K = 6).
    match = re.fullmatch(r"\(2, 3\) \[(\d+) (\d+)\]", single)
    assert match and all(1 <= int(k) <= 6 for k in match.groups()), single
    assert batched == "(8, 2, 3)", batched
