"""Prompt templates: built-ins load with their placeholders, user files override them, mistakes are named."""

from __future__ import annotations

import pytest

from vlasteer.errors import ConfigError
from vlasteer.prompts import BUILTIN
from vlasteer.prompts import load_prompt

NEEDS = {
    "narrator_decompose": {"instruction", "num_frames"},
    "narrator_narrate": {"instruction", "subtasks", "num_frames", "num_subtasks"},
    "perturber_trajectory": {"instruction", "sequence", "length", "n"},
    "perturber_phrase": {"instruction", "phrases", "count", "n"},
    "repair": {"error", "format"},
}


@pytest.mark.parametrize("name", BUILTIN)
def test_builtin_templates_render_with_the_values_their_stage_fills(name):
    template = load_prompt(name, required=NEEDS[name])
    assert template.placeholders() == NEEDS[name]
    text = template.render(**{k: f"<{k}>" for k in NEEDS[name]})
    assert "$" not in text
    assert all(f"<{k}>" in text for k in NEEDS[name])


def test_user_file_overrides_and_dollars_and_braces(tmp_path):
    path = tmp_path / "mine.txt"
    path.write_text('Costs $$5. Task: $instruction. Reply {"subtasks": []}')
    template = load_prompt("narrator_decompose", str(path), required=["instruction"])
    assert template.render(instruction="sort") == 'Costs $5. Task: sort. Reply {"subtasks": []}'
    assert template.source == str(path)


def test_mistakes_are_config_errors_naming_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_prompt("repair", str(tmp_path / "missing.txt"))
    with pytest.raises(ConfigError, match="no built-in prompt 'nope'"):
        load_prompt("nope")
    path = tmp_path / "extra.txt"
    path.write_text("Task $instruction for $robot_name")
    with pytest.raises(ConfigError, match=r"\$robot_name.*available: \$instruction"):
        load_prompt("narrator_decompose", str(path)).render(instruction="x")
