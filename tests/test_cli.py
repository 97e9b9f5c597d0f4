"""The console entry point and the config plumbing every command is built on."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from vlasteer import cli
from vlasteer.config import get_preset
from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import check_name


@dataclasses.dataclass(frozen=True)
class _Cfg:
    episodes: int = 4
    """Episodes per task."""
    name: str = "x"
    """A name."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")


_PRESETS = {"quick": _Cfg(episodes=2, name="q"), "full": _Cfg(episodes=50, name="f")}


def test_help_lists_commands(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_suggests_the_close_one(capsys):
    assert cli.main(["rendr"]) == 2
    err = capsys.readouterr().err
    assert "Did you mean 'render'" in err
    assert "Traceback" not in err


def test_check_name_lists_valid_names():
    with pytest.raises(UnknownNameError) as info:
        check_name("task", "cube_sortt", ["cube_sort", "cube_mug"])
    message = str(info.value)
    assert "cube_sortt" in message
    assert "Did you mean 'cube_sort'" in message
    assert "cube_mug" in message


def test_parse_starts_from_the_named_preset_and_overrides_fields():
    cfg = parse(_Cfg, ["--preset", "full", "--episodes", "7"], prog="t", description="d", presets=_PRESETS)
    assert cfg == _Cfg(episodes=7, name="f")
    cfg = parse(_Cfg, ["--preset=quick"], prog="t", description="d", presets=_PRESETS)
    assert cfg == _Cfg(episodes=2, name="q")


def test_parse_default_preset_is_the_first():
    assert parse(_Cfg, [], prog="t", description="d", presets=_PRESETS) == _PRESETS["quick"]


def test_preset_typo_gets_did_you_mean():
    with pytest.raises(UnknownNameError, match="Did you mean 'quick'"):
        get_preset(_PRESETS, "quik")


def test_invalid_field_value_is_a_readable_error(capsys):
    with pytest.raises(SystemExit) as info:
        parse(_Cfg, ["--episodes", "0"], prog="t", description="d")
    assert info.value.code == 2
    assert "episodes must be >= 1" in capsys.readouterr().err


def test_config_validation_runs_when_built_in_code():
    with pytest.raises(ConfigError, match="episodes must be >= 1"):
        _Cfg(episodes=0)


def test_write_json_handles_numpy_dataclasses_and_infinity(tmp_path):
    path = write_json(
        tmp_path / "sub" / "r.json", {"cfg": _Cfg(), "x": np.float32(0.5), "a": np.arange(3), "q": math.inf}
    )
    data = json.loads(path.read_text())
    assert data == {"cfg": {"episodes": 4, "name": "x"}, "x": 0.5, "a": [0, 1, 2], "q": "inf"}
    assert not list(tmp_path.rglob("*.tmp"))


def test_console_script_runs_as_a_module():
    out = subprocess.run(
        [sys.executable, "-m", "vlasteer.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip()


def test_render_dispatches_on_env_flag():
    from vlasteer.render import split_env_flag

    assert split_env_flag(["--out", "x"]) == ("tabletop", ["--out", "x"])
    assert split_env_flag(["--env", "libero", "--out", "x"]) == ("libero", ["--out", "x"])
    assert split_env_flag(["--env=libero"]) == ("libero", [])
    with pytest.raises(UnknownNameError, match="Did you mean 'libero'"):
        split_env_flag(["--env", "libro"])
