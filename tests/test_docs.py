"""The docs cannot drift from the code: quoted code lines exist verbatim in the script their page
documents, Python examples call what the scripts define, and no link leaves the repository."""
import ast
import glob
import importlib
import inspect
import json
import os
import re
import sys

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
               for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names
               if alias.name + ".py" in PAGES.values()}  # the scripts', not torch's
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                isinstance(node.func.value, ast.Name) and node.func.value.id in modules:
            module = modules[node.func.value.id]
            assert hasattr(module, node.func.attr), f"{path}: {module.__name__}.{node.func.attr} does not exist"
            parameters = inspect.signature(getattr(module, node.func.attr)).parameters
            for keyword in node.keywords:
                assert keyword.arg is None or keyword.arg in parameters, f"{path}: {node.func.attr}() has no argument {keyword.arg!r}"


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


# -- docs/results.md: the numbers its prose quotes, recomputed from the committed run data ---------
RESULTS = os.path.join(ROOT, "benchmark", "results")


def runs_of(folder: str) -> list:
    """(run.json, scalars) of every run in a results folder; scalars {tag: {step: value}} (a repeated
    step keeps its last row, as plot.py reads it)."""
    import csv

    out = []
    for run_dir in sorted(glob.glob(os.path.join(RESULTS, folder, "runs", "*"))):
        with open(os.path.join(run_dir, "run.json")) as f:
            info = json.load(f)
        scalars = {}
        with open(os.path.join(run_dir, "scalars.csv")) as f:
            for row in csv.DictReader(f):
                scalars.setdefault(row["tag"], {})[int(row["step"])] = float(row["value"])
        out.append((info, scalars))
    return out


def by_seed(folder: str, tag: str, step: int, **match) -> dict:
    """{seed: value of `tag` at `step`} for the runs whose run.json has the given values."""
    return {info["seed"]: scalars[tag][step] for info, scalars in runs_of(folder)
            if all(info[key] == value for key, value in match.items())}


def mean(values) -> float:
    values = list(values)
    return sum(values) / len(values)


def test_results_page_numbers_are_those_of_the_committed_runs():
    """Each number below is recomputed from `benchmark/results/` and `benchmark/reference/` and must
    appear in docs/results.md as the page writes it (a page edited without its data, or data rerun
    without the page, fails here)."""
    import csv

    with open(os.path.join(ROOT, "docs", "results.md")) as f:
        page = " ".join(f.read().split())  # line breaks do not matter
    fig1 = "fig1_cpu_actor_q_mean"
    dormant_7k = [mean(by_seed(fig1, "dormant/critic", 7000, replay_ratio=k).values()) for k in (1, 4, 16)]
    dormant_20k = [mean(by_seed(fig1, "dormant/critic", 20000, replay_ratio=k).values()) for k in (1, 4, 16)]
    k16 = {step: by_seed(fig1, "eval/episodic_return", step, replay_ratio=16) for step in (17500, 20000)}
    minutes = {k: sorted(info["wall_s"] / 60 for info, _ in runs_of(fig1) if info["replay_ratio"] == k) for k in (1, 4)}
    resumed = [info["name"] for info, _ in runs_of(fig1) if "--resume" in info["command"]]
    scaleac = by_seed("redq_scaleac_cheetah_sr_sac_networks", "eval/episodic_return", 15000, method="scaleac")
    without = by_seed("scaleac_no_sp_no_ras_cheetah_cpu", "eval/episodic_return", 15000, method="scaleac")
    reference = {}
    with open(os.path.join(ROOT, "benchmark", "reference", "sr_sac_authors_cheetah-run.csv")) as f:
        for row in csv.DictReader(f):
            reference.setdefault((row["method"], int(row["step"])), []).append(float(row["eval/episodic_return"]))
    assert resumed == ["sac-critic-rr__Hopper-v5__rr16__s3"]  # the only resumed run: the page says so
    expected = [
        f"within {max(dormant_7k) - min(dormant_7k):.4f}",
        "at 20k: " + ", ".join(f"{v:.3f}" for v in dormant_20k),
        f"climbs to {mean(k16[17500].values()):.0f} at 17.5k and falls to {mean(k16[20000].values()):.0f} at 20k",
        f"seed 2 {k16[17500][2]:.0f} -> {k16[20000][2]:.0f}",
        f"{minutes[1][0]:.1f}, {minutes[1][1]:.1f} and {minutes[1][2]:.1f} minutes for K = 1",
        f"{minutes[4][0]:.0f}-{minutes[4][2]:.1f} for K = 4",
        "add " + ", ".join(f"{scaleac[s] - without[s]:.1f}" for s in (1, 2)) + f" and {scaleac[3] - without[3]:.1f}",
        f"195-420 and {min(reference['redq-authors', 50000]):.0f}-{max(reference['redq-authors', 50000]):.0f} at 50k",
        f"(mean {mean(reference['sr-sac-authors', 50000]):.0f})",
    ]
    missing = [text for text in expected if text not in page]
    assert not missing, f"docs/results.md does not say what its data say: {missing}"


# -- code names the docs cite exist in the scripts ------------------------------------------------
def script_names(script: str) -> dict:
    """{top-level name: set of its members} of a script: functions, classes (their methods, fields and
    `self.x` attributes) and module constants."""
    with open(os.path.join(ROOT, script)) as f:
        tree = ast.parse(f.read())
    names = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            members = set()
            for sub in ast.walk(node) if isinstance(node, ast.ClassDef) else []:
                if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    members.add(sub.name)
                elif isinstance(sub, ast.AnnAssign) and isinstance(sub.target, ast.Name):
                    members.add(sub.target.id)
                elif isinstance(sub, ast.Attribute) and isinstance(sub.value, ast.Name) and sub.value.id == "self":
                    members.add(sub.attr)
            names[node.name] = members
        elif isinstance(node, ast.Assign):
            names.update({t.id: set() for t in node.targets if isinstance(t, ast.Name)})
    return names


def missing_code_names(text: str, names: dict) -> list:
    """The names `text` cites that the script lacks: every plain or dotted name in the code column of
    its code map (`| what | code |` tables), and every `Class.member` of one of the script's classes."""
    cited = set()
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cited |= {s for s in re.findall(r"`([^`\n]+)`", line.split("|")[-2]) if re.fullmatch(r"[A-Za-z_]\w*(\.\w+)*", s)}
    cited |= {s for s in re.findall(r"`([A-Z]\w*\.\w+)`", text) if s.split(".")[0] in names}
    every_member = set().union(*names.values())
    missing = []
    for name in sorted(cited):
        head, *rest = name.split(".")
        if name.endswith((".py", ".md", ".json")) or head in ("torch", "np", "F", "nn"):
            continue
        if head in names:
            ok = not rest or rest[0] in names[head]
        else:  # `agent.logged`, `initial_params`: a member of one of the script's classes
            ok = (rest[-1] if rest else head) in every_member
        if not ok:
            missing.append(name)
    return missing


CODE_MAP_TABLE = re.compile(r"^\| (what|Algorithm \d) \| code", re.M)


@pytest.mark.parametrize("page", list(PAGES))
def test_every_code_name_a_page_cites_exists_in_its_script(page):
    with open(os.path.join(ROOT, "docs", page)) as f:
        text = f.read()
    assert CODE_MAP_TABLE.search(text), "the page has no code map: the check would be empty"
    start = CODE_MAP_TABLE.search(text).start()
    code_map = text[start:text.index("\n\n", start)]
    prose = text.replace(code_map, "")
    names = script_names(PAGES[page])
    missing = missing_code_names(code_map, names) + [n for n in missing_code_names(prose, names)
                                                     if re.fullmatch(r"[A-Z]\w*\.\w+", n)]
    assert not missing, f"docs/{page} cites code names {PAGES[page]} does not have: {missing}"


def test_the_code_name_check_catches_a_name_that_does_not_exist():
    names = script_names("sac_rr.py")
    table = "| what | code |\n|---|---|\n| bad input | `check_env_id`, `fractional_replay_ratio`, `SAC.reset` |\n"
    assert missing_code_names(table, names) == ["fractional_replay_ratio"]
    assert missing_code_names("`SAC.no_such_method` and `ReplayBuffer.sample`", names) == ["SAC.no_such_method"]


def test_every_class_member_the_teaching_pages_cite_exists():
    """Every page (docs/*.md and the README: learn.md and results.md walk through the code by name):
    each `Class.member` of one of the scripts' classes that it cites exists."""
    names = {}
    for script in PAGES.values():
        for name, members in script_names(script).items():
            names.setdefault(name, set()).update(members)
    for path in DOCS:
        with open(path) as f:
            text = f.read()
        missing = [n for n in missing_code_names(text, names) if re.fullmatch(r"[A-Z]\w*\.\w+", n)]
        assert not missing, f"{os.path.relpath(path, ROOT)} cites code names no script has: {missing}"


# -- docs/learn.md: the worked numbers, recomputed from the scripts' own schedules -----------------
def test_the_worked_numbers_of_learn_md_are_the_scripts_schedules(tmp_path, monkeypatch):
    """learn.md's run at replay ratio 64 and its timeline: the event and reset counts from the same
    schedules benchmark/timeline.py reads, the actor's steps of one env step from a real train() step,
    the arithmetic from the scripts' defaults. A changed default or schedule makes the page wrong."""
    sys.path.insert(0, os.path.join(ROOT, "benchmark"))
    import timeline
    import scaleac_state as sa
    from conftest import trained

    with open(os.path.join(ROOT, "docs", "learn.md")) as f:
        text = " ".join(f.read().split())
    said = []
    for env_id in timeline.SUITES.values():
        total = timeline.run_length(env_id)
        events = timeline.shrink_perturb_steps(env_id, total)
        learning_starts = sa.resolve(sa.Args(env_id=env_id)).learning_starts
        trained_events = [t for t in events if t > learning_starts]
        resets = timeline.sr_sac_reset_steps(env_id, total)
        said.append((len(events), len(trained_events), learning_starts, resets))
    (mujoco_events, mujoco_trained, mujoco_start, mujoco_resets), (dmc_events, dmc_trained, dmc_start, dmc_resets) = said
    assert (f"{mujoco_events} S&P events, {mujoco_trained} after the {mujoco_start:,} random steps, and SR-SAC "
            f"resets at {mujoco_resets[0] // 1000}k, {mujoco_resets[1] // 1000}k, ..., {mujoco_resets[-1] // 1000}k "
            f"({len(mujoco_resets)})") in text
    assert (f"{dmc_events} events, {dmc_trained} after the {dmc_start:,} random steps, and {len(dmc_resets)} resets "
            f"from {dmc_resets[0] // 1000}k to {dmc_resets[-1] // 1000}k") in text
    assert f"S&P fires at every multiple of 2,000: {mujoco_events} events" in text
    lengths = {env_id: sa.resolve(sa.Args(env_id=env_id)).total_timesteps // 1000 for env_id in
               ("Humanoid-v5", "Walker2d-v5", "Ant-v5", "Hopper-v5")}
    assert set(list(lengths.values())[:3]) == {timeline.run_length("Humanoid-v5") // 1000}
    assert (f"(Humanoid-v5 for {lengths['Humanoid-v5']}k env steps, the length `--total-timesteps` resolves to when "
            f"it is not given, as on Walker2d-v5 and Ant-v5; Hopper-v5's is {lengths['Hopper-v5']}k") in text
    assert f"It prints: MuJoCo (Humanoid-v5, {lengths['Humanoid-v5']}k env steps)" in text
    assert f"so {mujoco_trained} act on trained critics" in text

    args = sa.resolve(sa.Args(env_id="Hopper-v5"))
    rr, batch, interval = args.replay_ratio, args.batch_size, args.shrink_perturb_interval
    assert (rr, args.policy_update_interval, args.num_critics) == (64, 20, 10)
    # one env step of train() at these ratios (small networks): which updates also step the actor
    monkeypatch.chdir(tmp_path)
    small = sa.Args(env_id="Hopper-v5", total_timesteps=101, learning_starts=100, batch_size=8, hidden_dim=8,
                    eval_interval=0, dormant_interval=0, checkpoint_interval=0, progress_bar=False)
    actor_steps = trained(sa, small)["actor_updates"]
    assert actor_steps == 4 and f"and {actor_steps} actor steps (after critic updates 20, 40, 60 and the last, 64" in text
    assert "The gaps between actor steps are therefore 20, 20, 20 and 4 critic updates" in text
    assert f"{rr} minibatches of {batch} transitions are sampled ({rr * batch:,} transition reads)" in text
    assert (f"Between two S&P events ({interval:,} env steps): {rr * interval:,} critic steps, "
            f"{actor_steps * interval:,} actor steps and {rr * batch * interval / 1e6:.1f} million transition reads") in text
    alpha = args.shrink_perturb_alpha
    assert (f"{alpha:.0%} after one, {alpha ** 5:.0%} after 5, {alpha ** 10:.0%} after 10, "
            f"{alpha ** 20:.1%} after 20") in text


def test_the_shrink_perturb_box_of_learn_md_runs_and_computes_what_the_script_does():
    """learn.md's plain-PyTorch S&P and RAS, run on a network that is not this project's: the same
    parameters as the script's shrink_perturb_ bit for bit, exactly Eq. (6) at alpha's ends, theta_0
    through a state_dict round trip, and RAS's one z per transition."""
    import copy

    import torch
    import scaleac_state as sa

    with open(os.path.join(ROOT, "docs", "learn.md")) as f:
        text = f.read()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "class ShrinkPerturb" in b)
    namespace = {}
    exec(compile(block, "learn.md", "exec"), namespace)
    torch.manual_seed(0)
    critic = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    critic_target = copy.deepcopy(critic)
    shrink_perturb = namespace["ShrinkPerturb"](critic, critic_target, alpha=0.8)
    initial = [p.detach().clone() for p in critic.parameters()]
    with torch.no_grad():
        for p in list(critic.parameters()) + list(critic_target.parameters()):
            p.add_(torch.randn_like(p))
    trained = [p.detach().clone() for p in critic.parameters()]
    expected = [p.clone() for p in trained]
    sa.shrink_perturb_(expected, initial, 0.8)
    shrink_perturb()
    assert all(torch.equal(p, e) for p, e in zip(critic.parameters(), expected))  # the script's own op
    for p, before, p0 in zip(critic.parameters(), trained, initial):
        torch.testing.assert_close(p, 0.8 * before + 0.2 * p0)
    saved = shrink_perturb.state_dict()
    fresh = namespace["ShrinkPerturb"](critic, critic_target, alpha=0.0)
    fresh.load_state_dict(saved)
    fresh()  # alpha 0: every parameter back to theta_0 exactly, the target's too
    assert all(torch.equal(p, p0) for p, p0 in zip(critic.parameters(), initial))
    assert all(torch.equal(p, p0) for p, p0 in zip(critic_target.parameters(), initial))

    obs, next_obs = torch.randn(64, 5), torch.randn(64, 5)
    scaled, scaled_next = namespace["random_amplitude_scaling"](obs, next_obs)
    z = scaled / obs
    torch.testing.assert_close(z, z[:, :1].expand(-1, 5))
    torch.testing.assert_close(scaled_next / next_obs, z)
    assert 0.8 <= z.min() and z.max() <= 1.2 and z[:, 0].std() > 0.05  # one z per transition, not one per batch


# -- docs/learn.md: the mechanism demo, its measures and its numbers -----------------------------
def test_the_mechanism_demo_measures_what_it_says_and_learn_md_quotes_its_output(tmp_path):
    """benchmark/shrink_perturb_small.py: srank_delta counts the singular values that hold 1 - delta of
    their sum; the distance to phi_0 after one S&P event is exactly alpha times the distance before;
    a tiny run of the whole demo ends; and every row of the committed results' tables is in learn.md."""
    import copy
    import dataclasses
    import subprocess

    import torch

    sys.path.insert(0, os.path.join(ROOT, "benchmark"))
    import shrink_perturb_small as demo
    import scaleac_state as sa
    from conftest import resolved_args

    features = torch.zeros(2, 256, 4)
    features[0, :4] = torch.diag(torch.tensor([1.0, 1.0, 1.0, 1.0]))  # four equal directions: rank 4
    features[1, :4] = torch.diag(torch.tensor([100.0, 1.0, 0.0, 0.0]))  # 100 / 101 of the sum in one: rank 1
    assert demo.srank(features[:1]) == 4 and demo.srank(features[1:]) == 1 and demo.srank(features) == 2.5
    args = resolved_args(sa, sa.Args(env_id="Hopper-v5", hidden_dim=16, num_critics=2), act_dim=3)
    agent = sa.ScaleAC(11, 3, -torch.ones(3), torch.ones(3), args, torch.device("cpu"))
    with torch.no_grad():
        for p in agent.qf.parameters():
            p.add_(torch.randn_like(p))
    for alpha in (0.8, 0.5, 0.0):
        trial = copy.deepcopy(agent)
        trial.args = dataclasses.replace(trial.args, shrink_perturb_alpha=alpha)
        before = demo.distance_to_initial(trial)
        trial.shrink_perturb()
        assert demo.distance_to_initial(trial) == pytest.approx(alpha * before, rel=1e-6, abs=1e-9)
    result = subprocess.run([sys.executable, os.path.join(ROOT, "benchmark", "shrink_perturb_small.py"), "--steps",
                             "1050", "--replay-ratio", "1", "--after-updates", "4", "--every", "2", "--seeds", "1",
                             "--alphas", "0.5", "1"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "largest |ratio - alpha| over seeds and alphas" in result.stdout
    layer = subprocess.run([sys.executable, os.path.join(ROOT, "benchmark", "shrink_perturb_small.py"), "--steps",
                            "1030", "--replay-ratio", "1", "--after-updates", "2", "--every", "2", "--seeds", "1",
                            "--alphas", "0.8", "--critic-norm", "layer"], capture_output=True, text=True, timeout=600,
                           cwd=tmp_path)
    assert layer.returncode == 0 and "--critic-norm layer" in layer.stdout, layer.stderr[-2000:]
    with open(os.path.join(ROOT, "benchmark", "results", "shrink_perturb_small.txt")) as f:
        rows = [line for line in f.read().splitlines() if line.startswith(("| alpha 0", "| alpha 1", "| no event"))]
    with open(os.path.join(ROOT, "docs", "learn.md")) as f:
        learn = f.read()
    assert len(rows) == 12 and all(row.split("|", 2)[2] in learn for row in rows)


def test_the_readmes_rlops_command_filters_on_what_the_scripts_log():
    """README's openrlbenchmark command for Figure 2: its W&B project is the scripts' default, its config keys
    (ceik, cen) are Args fields, each filtered exp_name is what the Figure 2 grid's runs record (the method's
    name), its env ids are the grid's, and its metric is a tag the scripts log."""
    import dataclasses
    import shlex

    import sac_rr
    import scaleac_state as sa

    sys.path.insert(0, os.path.join(ROOT, "benchmark"))
    import sweep

    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    block = readme.split("<!-- rlops-figure-2 -->\n```bash\n", 1)[1].split("```", 1)[0]
    words = shlex.split(block.replace("\\\n", " "))
    query = dict(pair.split("=", 1) for pair in words[words.index("--filters") + 1].lstrip("?").split("&"))
    names = [word.split("?")[0] for word in words[words.index("--filters") + 2:words.index("--env-ids")]]
    env_ids = words[words.index("--env-ids") + 1:next(i for i, w in enumerate(words) if w.startswith("--no-"))]
    with open(os.path.join(ROOT, "benchmark", "sweeps", "paper_fig2.json")) as f:
        points = sweep.expand_grid(json.load(f))
    recorded = {sweep.load_script(p.script).resolve(sweep.load_script(p.script).parse_args(p.argv(0))).exp_name
                for p in points if p.seed == 1}
    assert query["wpn"] == sac_rr.Args().wandb_project_name == sa.Args().wandb_project_name
    assert {query["ceik"], query["cen"]} <= {f.name for f in dataclasses.fields(sa.Args)}
    assert set(names) == recorded and env_ids == list(dict.fromkeys(p.env_id for p in points))
    assert all(f'"{query["metric"]}"' in open(os.path.join(ROOT, script)).read()
               for script in ("sac_rr.py", "scaleac_state.py"))


def test_learn_mds_worked_numbers_of_the_sp_section_are_the_demos_output():
    """Each worked number in learn.md's S&P section, as the committed benchmark/results/shrink_perturb_small.txt
    prints it (its tables' means over seeds and ranges; units per seed from its per-seed lines; the ratio
    check), so that a change in the output or a slip in the prose fails here."""
    with open(os.path.join(ROOT, "benchmark", "results", "shrink_perturb_small.txt")) as f:
        text = f.read()
    seeds = [json.loads(line) for line in text.splitlines() if line.startswith('{"seed"') and '"alpha"' in line]
    tables, measure = {}, None
    for line in text.splitlines():
        if line.startswith(("critics' dormant ratio", "srank of the", "||phi - phi_0||")):
            measure = line.split()[0 if line.startswith("srank") else 1]
        elif line.startswith(("| alpha 0", "| alpha 1", "| no event")) and measure:
            label, *cells = [cell.strip() for cell in line.strip("|").split("|")]
            tables[(measure, label)] = [cell.split(" [")[0] for cell in cells]  # before, right after, 800, 1600
            tables[(measure, label, "range")] = [cell.split(" [")[1].rstrip("]").split(", ") for cell in cells]
    dormant, srank = (lambda label, i, m=m: tables[(m, label)][i] for m in ("dormant", "srank"))

    def units(label_a: float, label_b: float) -> list:  # per seed, dormant units of 1,024 at 1,600 updates
        runs = {alpha: {r["seed"]: r["1600"]["dormant"] for r in seeds if r["alpha"] == alpha} for alpha in (label_a, label_b)}
        return sorted(round((runs[label_a][seed] - runs[label_b][seed]) * 1024) for seed in runs[label_a])

    low, high = (float(v) * 100 for v in tables[("dormant", "alpha 0", "range")][1])
    ratio = text.split("largest |ratio - alpha| over seeds and alphas: ")[1].split()[0]
    fewer, moved = units(1.0, 0.5), [abs(u) for u in units(1.0, 0.8)]
    expected = [
        f"({dormant('alpha 0.5', 0)} to {dormant('alpha 0.5', 1)} on average",
        f"({dormant('alpha 0.5', 3)} after 1,600 updates, against {dormant('no event', 3)} without",
        f"{fewer[0]} to {fewer[-1]} fewer dormant units",
        f"({srank('alpha 0.5', 0)} to {srank('alpha 0.5', 1)}, still {srank('alpha 0.5', 3)} after 1,600 updates",
        f"({dormant('alpha 0', 3)} against {dormant('no event', 3)})",
        f"({srank('alpha 0', 3)} against {srank('no event', 3)})",
        f"({srank('alpha 0.8', 0)} to {srank('alpha 0.8', 1)}, {srank('alpha 0.8', 3)} after 1,600 updates",
        f"({dormant('alpha 0.8', 3)} against {dormant('no event', 3)} after 1,600 updates: {min(moved)} to "
        f"{max(moved)} units",
        f"reads {low:.1f}-{high:.1f}% of the critics' units dormant", f"to within {ratio} of alpha"]
    with open(os.path.join(ROOT, "docs", "learn.md")) as f:
        learn = " ".join(f.read().split())
    for sentence in expected:
        assert sentence in learn, sentence


# -- docs/plasticity.md: the small study's numbers, from its committed results ---------------------
def test_plasticity_mds_small_study_is_the_committed_results_output():
    """benchmark/results/critic_norm_small.txt is what critic_norm_small.py --report-only prints from the
    committed .jsonl (so the text was not edited apart from its data), the page's two tables are its rows,
    and each number of the page's prose is recomputed here from the .jsonl."""
    import statistics
    import subprocess

    study = os.path.join(ROOT, "benchmark", "critic_norm_small.py")
    results = os.path.join(ROOT, "benchmark", "results", "critic_norm_small.jsonl")
    report = subprocess.run([sys.executable, study, "--results", results, "--report-only"], capture_output=True,
                            text=True, timeout=600, cwd=ROOT)
    assert report.returncode == 0, report.stderr[-2000:]
    with open(os.path.join(ROOT, "benchmark", "results", "critic_norm_small.txt")) as f:
        committed = f.read()
    assert committed.rsplit("\nwrote ", 1)[0].rstrip("\n") == report.stdout.rstrip("\n")
    with open(os.path.join(ROOT, "docs", "plasticity.md")) as f:
        page = f.read()
    blocks = committed.split("\n\n")
    table_rows = [row for block in blocks if block.startswith(("phase 1, the critics' dormant", "1600 updates after"))
                  for row in block.splitlines()[3:]]
    assert len(table_rows) == 8 and all(row in page for row in table_rows)
    with open(results) as f:
        runs = [json.loads(line) for line in f]

    def values(ratio, norm, pick):  # by seed
        return [pick(r) for r in sorted(runs, key=lambda r: r["seed"])
                if r["replay_ratio"] == ratio and r["critic_norm"] == norm]

    def phase1(ratio, norm, step):
        return values(ratio, norm, lambda r: r["dormant/critic logged"][step])

    def reading(ratio, norm, alpha, point, key):
        return statistics.mean(values(ratio, norm, lambda r: r["alphas"][alpha][point][key]))

    def logged_srank(norm, step):
        return statistics.mean(values(32, norm, lambda r: r["plasticity/critic_srank logged"][step]))

    def fewer_dormant_units(ratio, norm):  # S&P against no event at the end, in units of the 1,024
        return statistics.mean(values(ratio, norm, lambda r: (r["alphas"]["1.0"]["1600"]["dormant"] -
                                                             r["alphas"]["0.8"]["1600"]["dormant"]) * 1024))

    def srank_gap(norm, point):
        return reading(32, norm, "0.8", point, "critic_srank") - reading(32, norm, "1.0", point, "critic_srank")

    held_out = {(ratio, norm, alpha, point): reading(ratio, norm, alpha, point, "held_out_td_error")
                for ratio in (32, 2) for norm in ("none", "layer") for alpha in ("0.8", "1.0")
                for point in ("before", "right after", "1600")}
    distance = {(key, norm): reading(32, norm, "0.8", "before", f"critic_{key}distance_to_init")
                for key in ("", "relative_") for norm in ("none", "layer")}
    dormant = {(ratio, alpha): reading(ratio, "none", alpha, "1600", "dormant") for ratio in (32, 2)
               for alpha in ("0.8", "1.0")}
    text = " ".join(page.split())
    expected = [
        f"{statistics.mean(phase1(32, 'layer', '2000')):.4f} of their units dormant at replay ratio 32 "
        f"({statistics.mean(phase1(2, 'layer', '2000')):.4f} at ratio 2), against "
        f"{statistics.mean(phase1(32, 'none', '2000')):.4f} ({statistics.mean(phase1(2, 'none', '2000')):.4f})",
        f"LayerNorm: {held_out[(32, 'layer', '0.8', '1600')]:.2f} against {held_out[(32, 'layer', '1.0', '1600')]:.2f}; "
        f"plain: {held_out[(32, 'none', '0.8', '1600')]:.2f} against {held_out[(32, 'none', '1.0', '1600')]:.2f}",
        f"they went from {statistics.mean(phase1(32, 'none', '1000')):.4f} (untrained, at 1,000 env steps) to "
        f"{statistics.mean(phase1(32, 'none', '1500')):.4f} (ratio 32) and {statistics.mean(phase1(2, 'none', '1500')):.4f}",
        f"largest dormant ratio at 2,000 env steps, {max(phase1(32, 'layer', '2000') + phase1(2, 'layer', '2000')):.4f}, "
        f"is below the plain critics' smallest, {min(phase1(32, 'none', '2000') + phase1(2, 'none', '2000')):.4f}",
        f"({logged_srank('layer', '2000'):.1f} against {logged_srank('none', '2000'):.1f} at ratio 32, from "
        f"{logged_srank('layer', '1000'):.1f} and {logged_srank('none', '1000'):.1f} at 1,000 env steps)",
        f"(relative distance {distance[('relative_', 'layer')]:.2f} against {distance[('relative_', 'none')]:.2f} "
        f"before the event; in absolute terms {distance[('', 'layer')]:.1f} against {distance[('', 'none')]:.1f}",
        f"(held-out: {held_out[(32, 'layer', '0.8', 'before')]:.2f} to {held_out[(32, 'layer', '0.8', 'right after')]:.2f} "
        f"at ratio 32), more than the plain critics' ({held_out[(32, 'none', '0.8', 'before')]:.2f} to "
        f"{held_out[(32, 'none', '0.8', 'right after')]:.2f})",
        f"moved by {fewer_dormant_units(2, 'layer'):.1f} units of the 1,024 or less on average "
        f"({fewer_dormant_units(32, 'layer'):.1f} at ratio 32)",
        f"({dormant[(32, '0.8')]:.4f} against {dormant[(32, '1.0')]:.4f} at ratio 32, "
        f"{fewer_dormant_units(32, 'none'):.1f} units of 1,024 on average, 5 of 5 seeds; "
        f"{fewer_dormant_units(2, 'none'):.1f} units at ratio 2)",
        f"(held-out at ratio 32: {held_out[(32, 'none', '0.8', '1600')]:.2f} against {held_out[(32, 'none', '1.0', '1600')]:.2f})",
        f"(LayerNorm at ratio 32: {srank_gap('layer', 'right after'):.1f} right after, {srank_gap('layer', '1600'):.1f} at "
        f"the end; plain: {srank_gap('none', 'right after'):.1f}, {srank_gap('none', '1600'):.1f})",
        f"(plain without the event: {held_out[(2, 'none', '1.0', 'before')]:.2f} to {held_out[(2, 'none', '1.0', '1600')]:.2f})"]
    assert fewer_dormant_units(2, "layer") >= abs(fewer_dormant_units(32, "layer"))  # "or less"
    assert all(held_out[(2, norm, alpha, "1600")] > held_out[(2, norm, alpha, "before")]
               for norm in ("none", "layer") for alpha in ("0.8", "1.0"))  # "rose ... in every cell"
    for sentence in expected:
        assert sentence in text, sentence
    assert phase1(2, "none", "1000") == phase1(32, "none", "1000")  # "both ratios read the same untrained critics"
    assert sorted({r["seed"] for r in runs}) == [1, 2, 3, 4, 5] and len(runs) == 20  # the seeds the page names


def test_plasticity_mds_hopper_curves_are_the_committed_runs(tmp_path):
    """docs/plasticity.md's Hopper-v5 section: its tables are what plot.py prints from the committed runs of
    benchmark/sweeps/hopper_critic_norm_cpu.json, and each claim of its prose holds in their scalars."""
    import subprocess

    folder = "hopper_critic_norm_cpu"
    result = subprocess.run([sys.executable, os.path.join(ROOT, "benchmark", "plot.py"), os.path.join(RESULTS, folder),
                             "--grid", os.path.join(ROOT, "benchmark", "sweeps", f"{folder}.json"), "--band", "range",
                             "--out", str(tmp_path / "figure"), "--table-steps", "3000", "5000", "7000", "9000"],
                            capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    with open(os.path.join(ROOT, "docs", "plasticity.md")) as f:
        page = f.read()
    rows = [line for line in result.stdout.splitlines() if line.startswith("| Hopper-v5 |")]
    assert len(rows) == 16 and all(row in page for row in rows)
    runs = {}
    for info, scalars in runs_of(folder):
        runs.setdefault(info["variant"] or info["default_variant"], {})[info["seed"]] = scalars
    assert {variant: sorted(seeds) for variant, seeds in runs.items()} == {
        v: [1, 2, 3] for v in ("plain_sp", "plain_no_sp", "layer_sp", "layer_no_sp")}

    def at(variant, tag, step):
        return [runs[variant][seed][tag][step] for seed in (1, 2, 3)]

    def mean_at(variant, tag, step):
        return mean(at(variant, tag, step))

    dormant = "dormant/critic"
    steps = sorted(runs["plain_sp"][1][dormant])
    layer, plain = ("layer_sp", "layer_no_sp"), ("plain_sp", "plain_no_sp")
    assert all(max(v for x in layer for v in at(x, dormant, s)) < min(v for x in plain for v in at(x, dormant, s))
               for s in steps if s >= 1500)
    events = {variant: [(runs[variant][seed][f"{dormant}_before_shrink_perturb"][s],
                         runs[variant][seed][f"{dormant}_after_shrink_perturb"][s])
                        for seed in (1, 2, 3) for s in (2000, 4000, 6000, 8000)] for variant in ("plain_sp", "layer_sp")}
    assert sum(after < before for before, after in events["plain_sp"]) == 12
    assert sum(after > before for before, after in events["layer_sp"]) == 10

    def signs(with_sp, without):  # (higher, lower, the same) on average over the readings from 2,500 on
        diffs = [mean_at(with_sp, dormant, s) - mean_at(without, dormant, s) for s in steps if s >= 2500]
        return sum(d > 1e-12 for d in diffs), sum(d < -1e-12 for d in diffs), sum(abs(d) <= 1e-12 for d in diffs)

    assert signs("layer_sp", "layer_no_sp") == (6, 7, 1) and signs("plain_sp", "plain_no_sp") == (7, 7, 0)
    assert len([s for s in steps if s >= 2500]) == 14
    ret = "eval/episodic_return"
    assert all(min(mean_at(x, ret, s) for x in layer) > max(mean_at(x, ret, s) for x in plain) for s in (6000, 7000, 8000))
    margin = min(v for x in layer for v in at(x, ret, 8000)) - max(v for x in plain for v in at(x, ret, 8000))
    assert margin > 0
    assert [mean_at(x, ret, 9000) < mean_at(y, ret, 9000) for x, y in (("layer_sp", "layer_no_sp"),
                                                                        ("plain_sp", "plain_no_sp"))] == [True, True]
    layer_2000 = mean(at("layer_sp", dormant, 2000) + at("layer_no_sp", dormant, 2000))
    untrained = [v for x in layer + plain for v in at(x, dormant, 500)]
    minutes = sorted(info["wall_s"] / 60 for info, _ in runs_of(folder))
    text = " ".join(page.split())
    expected = [
        f"to {mean_at('plain_sp', dormant, 9000):.4f} with S&P and {mean_at('plain_no_sp', dormant, 9000):.3f} without "
        f"at 9,000 env steps, from at most {max(untrained):.4f} at 500",
        f"from {layer_2000:.4f} at 2,000 to {mean_at('layer_sp', dormant, 9000):.4f} with S&P and "
        f"{mean_at('layer_no_sp', dormant, 9000):.4f} without at 9,000, above the untrained critics' "
        f"{min(untrained):.4f} to {max(untrained):.4f}",
        f"(by {margin:.3f} at the closest pair)",
        f"({max(at('layer_no_sp', ret, 9000)):.1f} without S&P, {min(at('layer_sp', ret, 9000)):.1f} with)",
        f"{minutes[0]:.1f} to {minutes[-1]:.1f} minutes a run"]
    for sentence in expected:
        assert sentence in text, sentence
    with_commits = set()
    for run_dir in glob.glob(os.path.join(RESULTS, folder, "runs", "*")):
        with open(os.path.join(run_dir, "config.json")) as f:
            with_commits.add(json.load(f)["commit"])
    assert {commit[:7] for commit in with_commits} == {"7b0b2ba", "8b45e8a"}  # the page names them
    assert not any("+" in commit for commit in with_commits)  # the script clean at both
