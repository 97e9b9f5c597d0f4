"""The paraphrase grammar's vocabulary: the table of objects, relations and action templates it knows.

``Vocabulary`` holds ``data/grammar.json`` (or a replacement, ``GrammarConfig.vocabulary``) and checks it on
load: a form names one object category, a relation form belongs to one relation, every template says
``{obj}`` (and ``{rel}`` with ``{target}`` or neither), and no colour doubles as an object form.
``load_vocabulary`` reads and caches it. The parser and generator over it are in ``grammar_parser.py``; the
perturber that draws rewrite rules from it is in ``grammar.py``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from dataclasses import field
from functools import lru_cache
from importlib import resources
from pathlib import Path

from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class Vocabulary:
    colors: tuple[str, ...]
    determiners: tuple[str, ...]
    objects: dict[str, tuple[str, ...]]
    """category -> surface forms (the first is the canonical one)."""
    relations: dict[str, tuple[str, ...]]
    actions: dict[str, tuple[str, ...]]
    """action -> templates that generate (and parse)."""
    parse_only: dict[str, tuple[str, ...]]
    """action -> templates that are recognised but never generated."""
    separators: tuple[str, ...]
    form_category: dict[str, str] = field(default_factory=dict)
    relation_class: dict[str, str] = field(default_factory=dict)

    @staticmethod
    def from_dict(data: dict, source: str) -> Vocabulary:
        def tuples(key: str) -> dict[str, tuple[str, ...]]:
            value = data.get(key, {})
            if not isinstance(value, dict) or not all(
                isinstance(v, list) and v and all(isinstance(s, str) and s.strip() for s in v)
                for v in value.values()
            ):
                raise ConfigError(f"grammar {source}: {key!r} must map names to non-empty lists of strings")
            return {k.lower(): tuple(s.lower().strip() for s in v) for k, v in value.items()}

        objects = tuples("objects")
        relations = tuples("relations")
        actions = tuples("actions")
        parse_only = tuples("parse_only")
        if not objects or not actions:
            raise ConfigError(f"grammar {source}: needs non-empty 'objects' and 'actions'")
        form_category: dict[str, str] = {}
        for category, forms in objects.items():
            for form in forms:
                if form in form_category and form_category[form] != category:
                    raise ConfigError(
                        f"grammar {source}: the form {form!r} names both {form_category[form]!r} and {category!r}; "
                        "a form must name one category, or rewrites could swap objects"
                    )
                form_category[form] = category
        relation_class: dict[str, str] = {}
        for name, forms in relations.items():
            for form in forms:
                if form in relation_class and relation_class[form] != name:
                    raise ConfigError(
                        f"grammar {source}: the relation form {form!r} is in {relation_class[form]!r} and {name!r}"
                    )
                relation_class[form] = name
        for name, templates in {**actions, **parse_only}.items():
            for template in templates:
                if "{obj}" not in template:
                    raise ConfigError(
                        f"grammar {source}: template {template!r} of action {name!r} lacks {{obj}}"
                    )
                if ("{rel}" in template) != ("{target}" in template):
                    raise ConfigError(
                        f"grammar {source}: template {template!r} needs both {{rel}} and {{target}} or neither"
                    )
        for name in parse_only:
            if name not in actions:
                raise ConfigError(
                    f"grammar {source}: parse_only action {name!r} has no generating templates in 'actions'"
                )
        separators = tuple(data.get("separators", [" and "]))
        colors = tuple(c.lower() for c in data.get("colors", []))
        overlap = sorted(set(colors) & set(form_category))
        if overlap:
            raise ConfigError(f"grammar {source}: {overlap} are listed both as colours and as object forms")
        return Vocabulary(
            colors=colors,
            determiners=tuple(d.lower() for d in data.get("determiners", ["the", "a", "an"])),
            objects=objects,
            relations=relations,
            actions=actions,
            parse_only=parse_only,
            separators=separators,
            form_category=form_category,
            relation_class=relation_class,
        )


@lru_cache(maxsize=8)
def load_vocabulary(path: str = "") -> Vocabulary:
    if path:
        file = Path(path).expanduser()
        source = str(file)
        text = file.read_text(encoding="utf-8")
    else:
        source = "builtin:perturbers/data/grammar.json"
        text = (
            resources.files("vlasteer.perturbers").joinpath("data/grammar.json").read_text(encoding="utf-8")
        )
    try:
        data = json.loads(text)
    except ValueError as err:
        raise ConfigError(f"grammar {source} is not valid JSON: {err}") from None
    return Vocabulary.from_dict(data, source)
