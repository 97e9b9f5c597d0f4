"""Prompt templates for the VLM narrator and the LLM perturber, as editable text files.

Templates use ``string.Template`` placeholders (``$instruction``), so JSON examples with braces need
no escaping; a literal dollar is ``$$``. Built-in templates live beside this file; every config that
takes a prompt also takes a path to a user's own template, which must use the same placeholders.
"""

from __future__ import annotations

import string
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from vlasteer.errors import ConfigError

BUILTIN = ("narrator_decompose", "narrator_narrate", "perturber_trajectory", "perturber_phrase", "repair")


@dataclass(frozen=True)
class PromptTemplate:
    name: str
    text: str
    source: str
    """Where the text came from: "builtin:<name>" or a file path (shown in errors)."""

    def placeholders(self) -> set[str]:
        found = set()
        for match in string.Template.pattern.finditer(self.text):
            name = match.group("named") or match.group("braced")
            if name:
                found.add(name)
        return found

    def render(self, **values: object) -> str:
        try:
            return string.Template(self.text).substitute({k: str(v) for k, v in values.items()})
        except KeyError as err:
            raise ConfigError(
                f"prompt template {self.source} uses the placeholder ${err.args[0]}, which this stage does not "
                f"fill; available: {', '.join('$' + k for k in sorted(values))}"
            ) from None
        except ValueError as err:
            raise ConfigError(
                f"prompt template {self.source} is malformed ({err}); write a literal $ as $$"
            ) from None


def load_prompt(name: str, override: str | Path = "", required: Iterable[str] = ()) -> PromptTemplate:
    """The built-in template ``name``, or the file at ``override`` when given; checks ``required`` placeholders."""
    if override:
        path = Path(override).expanduser()
        if not path.is_file():
            raise ConfigError(
                f"prompt file {str(path)!r} for {name} does not exist; pass an existing .txt file or '' for the built-in"
            )
        template = PromptTemplate(name, path.read_text(encoding="utf-8"), str(path))
    else:
        if name not in BUILTIN:
            raise ConfigError(f"no built-in prompt {name!r}; built-in prompts: {', '.join(BUILTIN)}")
        text = resources.files(__package__).joinpath(f"{name}.txt").read_text(encoding="utf-8")
        template = PromptTemplate(name, text, f"builtin:{name}")
    missing = sorted(set(required) - template.placeholders())
    if missing:
        raise ConfigError(
            f"prompt template {template.source} lacks the placeholder(s) {', '.join('$' + m for m in missing)}; "
            "the stage needs them to say what to do"
        )
    return template
