"""The infrastructure the scripts share is the same text in each (CleanRL keeps its copies in sync by
hand; here this test does). A definition listed here must be identical, decorators and docstring
included, in every script named beside it; `diff sac_rr.py scaleac_state.py` then shows what
ScaleAC adds to SAC, with the renames that come with it (SAC's two critics and their flags against
REDQ's ensemble of N), and no infrastructure."""
import ast
import os

import pytest

from conftest import ROOT

STATE = ("sac_rr.py", "scaleac_state.py")
ALL = STATE + ("scaleac_pixel.py",)
SHARED = {
    # the algorithm part: networks, replay, the dormant metric, evaluation
    **{name: STATE for name in ["init_layer_", "EnsembleLinear", "EnsembleCritic", "Actor", "ReplayBuffer",
                                "evaluate", "dormant_scores", "is_dmc",
                                "EnsembleLayerNorm"]},
    **{name: ALL for name in ["uniform_indices", "dormant_ratios", "zero_optimizer_state_", "training_device",
                              "feature_ranks", "parameter_measures"]},
    # the appendix
    **{name: STATE for name in ["DMCEnv", "configure_rendering", "make_env", "dmc_task", "check_env_id", "Run",
                                "keep_freed_cpu_memory", "CudaGraphed", "make_update_step", "write_model_file",
                                "EvaluateArgs", "evaluate_saved"]},
    **{name: ALL for name in ["new_run_dir", "check_run_dir", "seed_everything", "CheckpointError", "NonFiniteError",
                              "save_checkpoint", "load_checkpoint", "check_resume_flags", "old_settings", "with_run_optimizer_flags",
                              "non_finite", "parse_args", "check_flag_rules", "FlagError", "require", "write_config",
                              "machine", "git_commit", "write_video", "method_defaults", "read_flags",
                              "field_docs", "checkpoint_flags"]},
}


def definitions(script: str) -> dict:
    """{name: source text} of every top-level function and class of a script."""
    with open(os.path.join(ROOT, script)) as f:
        source = f.read()
    lines = source.split("\n")
    return {node.name: "\n".join(lines[node.lineno - 1 - len(node.decorator_list):node.end_lineno])
            for node in ast.parse(source).body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}


@pytest.mark.parametrize("name", sorted(SHARED))
def test_shared_definition_is_the_same_text_in_every_script(name):
    texts = {script: definitions(script).get(name) for script in SHARED[name]}
    missing = [script for script, text in texts.items() if text is None]
    assert not missing, f"{name} is missing from {missing}"
    first, *others = SHARED[name]
    for script in others:
        assert texts[script] == texts[first], f"{name} differs between {first} and {script}"
