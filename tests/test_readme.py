"""The README: its import example runs as written, it stays within a user's 300 lines, its links resolve."""
import os
import re

README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")


def test_readme_update_function_example_runs():
    text = open(README).read()
    marker = text.index("<!-- readme-example: executed by tests/test_readme.py")
    code = re.search(r"```python\n(.*?)```", text[marker:], re.S).group(1)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert "critic_loss" in namespace["metrics"] and "q_tilde" in namespace["metrics"]
    assert float(namespace["state"].q_alpha) > 0  # the calibration step set a threshold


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
