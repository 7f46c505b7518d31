"""The README: its import example runs as written, it stays within a user's 300 lines, its links resolve."""
import math
import os
import re
from fractions import Fraction

import numpy as np
import pytest

README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")


def test_readme_update_function_example_runs():
    text = open(README).read()
    marker = text.index("<!-- readme-example: executed by tests/test_readme.py")
    code = re.search(r"```python\n(.*?)```", text[marker:], re.S).group(1)
    from cac_jax.agents import csac
    namespace, seen = {}, []
    real_step = csac.calibration_step

    def calibration_step(cfg, nets, state, calib, key):  # what the example calibrates on, kept
        seen.append((nets, state, calib))
        return real_step(cfg, nets, state, calib, key)

    csac.calibration_step = calibration_step
    try:
        exec(compile(code, "README.md", "exec"), namespace)
    finally:
        csac.calibration_step = real_step
    assert "critic_loss" in namespace["metrics"] and "q_tilde" in namespace["metrics"]
    # the threshold the example's calibration set (csac.update keeps it) is the exact conformal
    # quantile of |Q1(s, a) - (r + gamma (1 - d) V_target(s'))| on its batch, computed here in float64
    (nets, state, calib), = seen
    config = namespace["config"]
    q1 = np.asarray(nets.critic.apply(state.critic.params, calib.observations, calib.actions)[0], np.float64)
    v_next = np.asarray(nets.value.apply(state.value_target, calib.next_observations), np.float64)
    y = np.asarray(calib.rewards, np.float64) + config.gamma * (1 - np.asarray(calib.terminals)) * v_next
    scores = np.sort(np.abs(q1 - y))
    k = math.ceil((scores.size + 1) * (1 - Fraction(str(config.miscoverage))))
    assert float(namespace["state"].q_alpha) == pytest.approx(scores[k - 1], rel=1e-5)


# the bar for a user's README (issue 36); reference material lives in docs/
README_MAX_LINES = 300


def test_readme_is_at_most_300_lines():
    lines = open(README).read().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; move reference material to docs/"


def test_readme_links_to_files_that_exist():
    root = os.path.dirname(README)
    text = open(README).read()
    targets = set(re.findall(r"\]\(([^)#\s]+)\)", text)) | set(re.findall(r"\b(docs/[\w.-]+\.md)\b", text))
    assert "docs/usage.md" in targets and "docs/agents.md" in targets
    missing = sorted(t for t in targets if not t.startswith("http") and not os.path.exists(os.path.join(root, t)))
    assert not missing, f"README.md points at {missing}, which do not exist"
