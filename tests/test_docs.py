"""The docs cannot drift from the code: quoted code lines exist verbatim in the script their page
documents, Python examples call what the scripts define, and no link leaves the repository."""
import ast
import glob
import importlib
import inspect
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = {"sac_rr.md": "sac_rr.py", "scaleac_state.md": "scaleac_state.py", "scaleac_pixel.md": "scaleac_pixel.py"}
DOCS = sorted(glob.glob(os.path.join(ROOT, "docs", "*.md"))) + [os.path.join(ROOT, "README.md")]


def quoted_code(page_text: str) -> list:
    """Inline code spans that quote a line of the script: with a `# ...` comment, a statement ending
    in `:`, or a call `name(...)`. (Quotes of other codebases, e.g. DrQ-v2's actor loss, are none of these.)"""
    spans = re.findall(r"`([^`\n]+)`", page_text)
    return [s for s in spans if not s.startswith("--") and
            ("# " in s or s.rstrip().endswith(":") or re.match(r"^[\w.]+\(", s))]


def in_script(span: str, script_lines: list) -> bool:
    """`span` on one line of the script, up to whitespace; `...` stands for anything."""
    regex = ".*?".join(r"\s+".join(re.escape(word) for word in part.split()) for part in span.split("..."))
    return any(re.search(regex, line) for line in script_lines)


@pytest.mark.parametrize("page", list(PAGES))
def test_quoted_code_lines_exist_in_the_script(page):
    with open(os.path.join(ROOT, "docs", page)) as f:
        spans = quoted_code(f.read())
    with open(os.path.join(ROOT, PAGES[page])) as f:
        lines = f.read().splitlines()
    assert spans, "the page quotes no code: the check would be empty"
    missing = [span for span in spans if not in_script(span, lines)]
    assert not missing, f"docs/{page} quotes code that {PAGES[page]} does not have: {missing}"


def test_the_check_catches_a_drifted_quote():
    lines = ["        for n_rr in range(1, args.replay_ratio + 1):  # Line 5"]
    assert in_script("for n_rr in range(1, args.replay_ratio + 1):  # Line 5", lines)
    assert in_script("rb.add(...)", ["            rb.add(obs, action, reward)  # Line 4"])
    assert not in_script("for n in range(1, args.replay_ratio + 1):  # Line 5", lines)


def python_blocks():
    for path in DOCS:
        with open(path) as f:
            for block in re.findall(r"```python\n(.*?)```", f.read(), re.S):
                yield os.path.relpath(path, ROOT), block


@pytest.mark.parametrize("path, block", list(python_blocks()))
def test_python_examples_call_what_the_scripts_define(path, block):
    """Every `module.function(..., keyword=...)` of an example names a function of the script and
    keywords its signature has."""
    tree = ast.parse(block)
    modules = {alias.asname or alias.name: importlib.import_module(alias.name)
               for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                isinstance(node.func.value, ast.Name) and node.func.value.id in modules:
            module = modules[node.func.value.id]
            assert hasattr(module, node.func.attr), f"{path}: {module.__name__}.{node.func.attr} does not exist"
            parameters = inspect.signature(getattr(module, node.func.attr)).parameters
            for keyword in node.keywords:
                assert keyword.arg in parameters, f"{path}: {node.func.attr}() has no argument {keyword.arg!r}"


@pytest.mark.parametrize("path", DOCS)
def test_no_link_leaves_the_repository(path):
    with open(path) as f:
        text = f.read()
    prose = re.sub(r"`[^`\n]*`", "", re.sub(r"```.*?```", "", text, flags=re.S))  # commands may name an index
    assert not re.search(r"https?://", prose), f"{path} links outside the repository"
    for target in re.findall(r"\]\(([^)#\s]+)", text):  # markdown links: a file of the repository
        resolved = os.path.normpath(os.path.join(os.path.dirname(path), target))
        assert resolved.startswith(ROOT + os.sep) and os.path.exists(resolved), f"{path}: broken link {target}"
    assert not re.search(r"`(\.\./|shared/)", text), f"{path} cites a file outside the repository"


def test_published_numbers_are_the_means_of_the_read_results_files():
    """docs/results.md, item 4: every published mean (and its range) is recomputed from the per-seed
    values copied from the authors' results files (benchmark/reference/*.csv), all seeds."""
    import csv

    values = {}
    for path in glob.glob(os.path.join(ROOT, "benchmark", "reference", "*.csv")):
        with open(path) as f:
            for row in csv.DictReader(f):
                values.setdefault((row["method"], row["env_id"], int(row["step"])), []).append(
                    float(row["eval/episodic_return"]))
    with open(os.path.join(ROOT, "docs", "results.md")) as f:
        section = f.read().split("## 4. Published numbers")[1].split("\n## ")[0]
    rows = [line.split("|")[1:-1] for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("| task |")]
    method_names = {"SR-SAC": "sr-sac-authors", "REDQ": "redq-authors"}
    checked = 0
    for task, method, published, steps, *_ in [[cell.strip() for cell in row] for row in rows]:
        name = method_names.get(method.split(" (")[0])
        if name is None or not published[0].isdigit():
            continue
        numbers = re.findall(r"([\d.]+) \(([\d.]+)-([\d.]+), (\d+)\)", published)
        step_values = [int(float(step.rstrip("kM")) * (1e6 if step.endswith("M") else 1e3))
                       for step in steps.split(" / ")]
        assert len(numbers) == len(step_values), (task, method)
        for (mean, low, high, n), step in zip(numbers, step_values):
            seeds = values[(name, task, step)]
            assert int(n) == len(seeds), (task, method, step)
            assert float(mean) == pytest.approx(sum(seeds) / len(seeds), abs=0.051), (task, method, step)
            assert (float(low), float(high)) == (min(seeds), max(seeds)), (task, method, step)
            checked += 1
    assert checked >= 7  # every published number of the table
