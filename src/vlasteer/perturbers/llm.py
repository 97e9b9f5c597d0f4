"""The LLM perturber: the paper's recipe over any OpenAI-compatible chat endpoint.

Trajectory mode: the seed sequence is compressed to its run-length segments (the subtask
instructions in order, as the paper sends "the decomposition used to train π^SFT"), the LLM is asked
to rewrite the entire segment sequence ``n`` ways (N = 16 in the paper), preserving the task's meaning
and varying verbs, nouns and both, and each rewrite is expanded back to the seed's replan-step
length. Phrase mode (the paper's ablation): the LLM paraphrases each distinct instruction
``n`` ways, and each ℓ_t of a rewrite draws its own paraphrase, independently of the others.

Replies are parsed as JSON. A rewrite with the wrong number of instructions, or an empty or
multi-line instruction, is dropped, as are duplicates and copies of the seed. While fewer than ``n``
usable rewrites are in hand, the LLM is re-asked (quoting what was wrong) up to ``max_attempts``
requests in all; then a ``PerturberError`` says what came back, unless ``accept_fewer`` is set.

The prompts are the editable templates ``prompts/perturber_trajectory.txt`` and
``prompts/perturber_phrase.txt``.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field

from vlasteer.chat.chat_config import ChatConfig
from vlasteer.chat.messages import Message
from vlasteer.chat.messages import assistant_message
from vlasteer.chat.messages import extract_json
from vlasteer.chat.messages import system_message
from vlasteer.chat.messages import user_message
from vlasteer.chat.openai_chat import ChatClient
from vlasteer.chat.openai_chat import ChatError
from vlasteer.errors import ConfigError
from vlasteer.perturber import LanguageSequence
from vlasteer.perturber import PerturberError
from vlasteer.perturber import check_request
from vlasteer.perturber import distinct_rewrites
from vlasteer.perturber import expand
from vlasteer.perturber import is_clean
from vlasteer.perturber import segments
from vlasteer.prompts import load_prompt


@dataclass(frozen=True)
class LLMPerturberConfig:
    """The LLM perturber: which endpoint, how patient, which prompts."""

    chat: ChatConfig = field(default_factory=ChatConfig)
    """The chat endpoint serving the LLM (the paper uses gpt-5.4 with high reasoning)."""
    max_attempts: int = 3
    """Requests per perturb call, first ask and re-asks together."""
    accept_fewer: bool = False
    """Return the usable rewrites in hand (at least one) instead of failing when fewer than n came back."""
    max_chars: int = 300
    """Longest usable instruction (pi0.5 truncates prompts at 200 tokens)."""
    system_prompt: str = ""
    """Optional system message."""
    trajectory_prompt: str = ""
    """Path of a template replacing the built-in ``perturber_trajectory.txt`` ('' = built-in)."""
    phrase_prompt: str = ""
    """Path of a template replacing the built-in ``perturber_phrase.txt`` ('' = built-in)."""
    repair_prompt: str = ""
    """Path of a template replacing the built-in ``repair.txt`` ('' = built-in)."""

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ConfigError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if self.max_chars < 1:
            raise ConfigError(f"max_chars must be >= 1, got {self.max_chars}")


def _numbered(items: Sequence[str]) -> str:
    return "\n".join(f"{i}. {s}" for i, s in enumerate(items, start=1))


def parse_rewrites(reply: str, length: int, max_chars: int) -> tuple[list[tuple[str, ...]], dict[str, int]]:
    """Usable rewrites of ``length`` instructions from a reply, and counts of what was dropped and why.

    Raises ``ValueError`` when the reply holds no list of rewrites at all.
    """
    value = extract_json(reply)
    if isinstance(value, dict):
        key = next((k for k in ("rewrites", "sequences", "candidates") if k in value), None)
        if key is None:
            raise ValueError(f'the JSON object has no "rewrites" key (keys: {sorted(value)})')
        value = value[key]
    if not isinstance(value, list):
        raise ValueError('"rewrites" must be a list of rewrites, each a list of instructions')
    usable: list[tuple[str, ...]] = []
    dropped = {"wrong_length": 0, "unclean": 0}
    for item in value:
        if isinstance(item, dict):
            item = next((v for v in item.values() if isinstance(v, list)), None)
        if isinstance(item, str) and length == 1:
            item = [item]
        if not isinstance(item, list) or len(item) != length:
            dropped["wrong_length"] += 1
            continue
        if not all(is_clean(p, max_chars) for p in item):
            dropped["unclean"] += 1
            continue
        usable.append(tuple(" ".join(p.split()) for p in item))
    return usable, dropped


def parse_paraphrases(reply: str, phrases: Sequence[str], max_chars: int) -> dict[int, list[str]]:
    """0-based phrase index -> usable paraphrases (clean, distinct, not the phrase itself)."""
    value = extract_json(reply)
    if isinstance(value, dict) and "paraphrases" in value:
        value = value["paraphrases"]
    if isinstance(value, list):
        value = {str(i): v for i, v in enumerate(value, start=1)}
    if not isinstance(value, dict):
        raise ValueError("expected a JSON object mapping each instruction number to a list of paraphrases")
    out: dict[int, list[str]] = {}
    for key, variants in value.items():
        index = int(key) - 1 if str(key).strip().isdigit() else None
        if index is None:  # keyed by the phrase itself
            index = next((i for i, p in enumerate(phrases) if p.lower() == str(key).strip().lower()), None)
        if index is None or not 0 <= index < len(phrases) or not isinstance(variants, list):
            continue
        seen = {phrases[index].lower().rstrip(".")}
        for variant in variants:
            if not is_clean(variant, max_chars):
                continue
            text = " ".join(variant.split())
            if text.lower().rstrip(".") in seen:
                continue
            seen.add(text.lower().rstrip("."))
            out.setdefault(index, []).append(text)
    return out


class LLMPerturber:
    """Rewrites seed sequences with an LLM behind an OpenAI-compatible endpoint."""

    def __init__(self, config: LLMPerturberConfig | None = None, *, client: ChatClient | None = None) -> None:
        self.config = config or LLMPerturberConfig()
        self.client = client or ChatClient(self.config.chat)
        cfg = self.config
        self._trajectory = load_prompt("perturber_trajectory", cfg.trajectory_prompt, ["sequence", "n"])
        self._phrase = load_prompt("perturber_phrase", cfg.phrase_prompt, ["phrases", "n"])
        self._repair = load_prompt("repair", cfg.repair_prompt, ["error"])

    def perturb(
        self, sequence: Sequence[str], task: str, n: int, *, mode: str = "trajectory", seed: int = 0
    ) -> list[LanguageSequence]:
        seq = check_request(sequence, n, mode)
        if mode == "phrase":
            return self._phrase_level(seq, task, n, seed)
        return self._trajectory_level(seq, task, n)

    # -- trajectory level ---------------------------------------------------------------------

    def _trajectory_level(self, seq: LanguageSequence, task: str, n: int) -> list[LanguageSequence]:
        cfg = self.config
        phrases, runs = segments(seq)
        text = self._trajectory.render(
            instruction=task, sequence=_numbered(phrases), length=len(phrases), n=n
        )
        messages = self._start(text)
        found: list[LanguageSequence] = []
        problems = ""
        for attempt in range(cfg.max_attempts):
            reply = self._complete(messages, "trajectory rewrites")
            try:
                usable, dropped = parse_rewrites(reply, len(phrases), cfg.max_chars)
            except ValueError as err:
                problems = f"the reply could not be parsed: {err}"
            else:
                before = len(found)
                found = distinct_rewrites(phrases, [*found, *usable], n)
                duplicates = len(usable) - (len(found) - before)
                problems = (
                    f"{len(found)} usable rewrites so far, {n} needed; in the last reply "
                    f"{dropped['wrong_length']} had the wrong number of instructions (need {len(phrases)}), "
                    f"{dropped['unclean']} had an empty, multi-line or over-long instruction, "
                    f"{max(duplicates, 0)} repeated the original or another rewrite"
                )
            if len(found) >= n:
                break
            if attempt + 1 < cfg.max_attempts:
                messages = [
                    *messages,
                    assistant_message(reply),
                    user_message(
                        self._repair.render(
                            error=problems
                            + f". Give {n - len(found)} more rewrites, different from the ones before",
                            format=f'{{"rewrites": [[...], ...]}} with {len(phrases)} instructions in each rewrite',
                        )
                    ),
                ]
        return [expand(r, runs) for r in self._enough(found, n, problems, "trajectory")]

    # -- phrase level -------------------------------------------------------------------------

    def _phrase_level(self, seq: LanguageSequence, task: str, n: int, seed: int) -> list[LanguageSequence]:
        cfg = self.config
        phrases = list(dict.fromkeys(seq))
        text = self._phrase.render(instruction=task, phrases=_numbered(phrases), count=len(phrases), n=n)
        messages = self._start(text)
        variants: dict[int, list[str]] = {}
        problems = ""
        for attempt in range(cfg.max_attempts):
            reply = self._complete(messages, "phrase paraphrases")
            try:
                for index, found in parse_paraphrases(reply, phrases, cfg.max_chars).items():
                    variants[index] = list(dict.fromkeys([*variants.get(index, []), *found]))
            except ValueError as err:
                problems = f"the reply could not be parsed: {err}"
            missing = [i + 1 for i in range(len(phrases)) if not variants.get(i)]
            if not missing:
                break
            problems = problems or f"instructions {missing} got no usable paraphrase"
            if attempt + 1 < cfg.max_attempts:
                messages = [
                    *messages,
                    assistant_message(reply),
                    user_message(
                        self._repair.render(
                            error=problems + ". Give paraphrases for every instruction number",
                            format='{"1": ["...", ...], "2": [...]}',
                        )
                    ),
                ]
                problems = ""
        missing = [i + 1 for i in range(len(phrases)) if not variants.get(i)]
        if missing and not cfg.accept_fewer:
            raise PerturberError(
                f"chat endpoint {cfg.chat.endpoint}: after {cfg.max_attempts} request(s) the LLM gave no usable "
                f"paraphrase of instruction(s) {missing} of {len(phrases)} ({problems or 'none came back'}). "
                "Check the model and the prompt, raise max_attempts, or set accept_fewer"
            )
        # Each position draws its own paraphrase; an instruction without one stays as it was.
        pools = {p: variants.get(i) or [p] for i, p in enumerate(phrases)}
        rng = random.Random(seed)
        draws = (tuple(rng.choice(pools[p]) for p in seq) for _ in range(50 * n))
        found = distinct_rewrites(seq, draws, n)
        return self._enough(found, n, "the paraphrases allow only this many distinct sequences", "phrase")

    # -- shared -------------------------------------------------------------------------------

    def _start(self, text: str) -> list[Message]:
        messages: list[Message] = (
            [system_message(self.config.system_prompt)] if self.config.system_prompt else []
        )
        return [*messages, user_message(text)]

    def _complete(self, messages: list[Message], what: str) -> str:
        try:
            return self.client.complete(messages)
        except ChatError as err:
            raise PerturberError(f"{what} request failed: {err}") from None

    def _enough(self, found: list, n: int, problems: str, mode: str) -> list:
        if len(found) >= n or (found and self.config.accept_fewer):
            return found[:n]
        raise PerturberError(
            f"chat endpoint {self.config.chat.endpoint}: {mode}-level perturbation got {len(found)} usable "
            f"rewrites of the {n} asked for after {self.config.max_attempts} request(s) ({problems}). "
            "Check the model and the prompt, raise max_attempts, or set accept_fewer"
        )
