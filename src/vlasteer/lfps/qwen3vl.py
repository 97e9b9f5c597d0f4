"""The paper's LFP: Qwen3-VL with LoRA, through transformers and peft.

Input: the agent-view and the wrist-view image (in that order) and the steering prompt template
``prompts/lfp_steer.txt`` with the task filled in, as one user turn of the checkpoint's chat template;
the model answers as the assistant. LoRA defaults are the paper's (r = 64, alpha = 128, dropout 0, on
the q, k, v, o, gate, up and down projections). Qwen3-VL's vision tower names its layers ``qkv``,
``proj`` and ``linear_fc*``, so these names adapt the language model only; the vision tower is frozen.

**No torchvision.** ``AutoProcessor`` would build Qwen3-VL's video processor, which needs
torchvision, and the default (torchvision) image-processor backend needs it too. We build the
processor from parts instead: ``AutoImageProcessor.from_pretrained(..., backend="pil")`` gives
``Qwen2VLImageProcessorPil`` (the PIL/numpy implementation that Qwen3-VL's image processor config maps
to), ``AutoTokenizer`` gives the tokenizer, and ``_ImageOnlyProcessor`` (a ``Qwen3VLProcessor``
whose constructor names no video processor, so ``ProcessorMixin`` never asks for one) joins them.
Images only; a video input raises.

**Features.** ``features`` is the last decoder layer's output after the final RMSNorm at the last
prompt token, i.e. the newline that ends the chat template's ``<|im_start|>assistant`` generation
prompt: the state after the whole prompt (both images, template and task), from which the first
answer token is predicted. Batches are left-padded so that this is position -1 of every row.

**Precision.** bf16 weights on a GPU that supports it (the paper trains in bfloat16), fp32 on CPU.
peft keeps the LoRA weights in fp32 either way, so AdamW's 1e-5 steps are not lost to rounding.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import asdict
from dataclasses import dataclass
from dataclasses import replace
from pathlib import Path
from typing import Any
from typing import Literal

import numpy as np
import torch
from torch.nn import functional as F

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_policy import read_manifest
from vlasteer.language_policy import write_manifest
from vlasteer.lfp_io import check_inputs
from vlasteer.lfp_io import clean_line
from vlasteer.lfp_training import TrainsWithFit
from vlasteer.lfps.qwen3vl_processor import build_processor

BACKEND = "qwen3vl"
ADAPTER_DIR = "adapter"
PROMPT_FILE = "prompt.txt"
PROMPTS_DIR = Path(__file__).resolve().parent.parent / "prompts"
IGNORE = -100
MODEL_TYPES = ("qwen3_vl", "qwen3_vl_moe")
"""Dense Qwen3-VL (2B/4B/8B/32B; tested on a tiny one) and the MoE variants (accepted, untested here)."""
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass(frozen=True)
class Qwen3VLLFPConfig:
    """How to build the Qwen3-VL LFP; stored with each saved adapter."""

    model: str = "Qwen/Qwen3-VL-4B-Instruct"
    """A Qwen3-VL checkpoint directory, or a hub id (needs the network or a filled hub cache)."""
    lora_r: int = 64
    """LoRA rank (paper: 64)."""
    lora_alpha: int = 128
    """LoRA alpha (paper: 128)."""
    lora_dropout: float = 0.0
    """LoRA dropout (paper: 0)."""
    target_modules: tuple[str, ...] = LORA_TARGETS
    """Module names that get LoRA adapters (paper: q, k, v, o, gate, up, down projections)."""
    prompt_template: str = "lfp_steer.txt"
    """Steering prompt: a file name in vlasteer/prompts/ or a path; ``{task}`` is replaced by the task."""
    max_new_tokens: int = 48
    """Generation limit per line."""
    dtype: Literal["auto", "bfloat16", "float32"] = "auto"
    """Weight dtype: auto = bfloat16 on a GPU that supports it, float32 otherwise."""
    device: str = "auto"
    """Torch device: auto = cuda when available, else cpu."""
    image_min_pixels: int | None = None
    """Override the image processor's minimum pixels per image (None: the checkpoint's)."""
    image_max_pixels: int | None = None
    """Override the image processor's maximum pixels per image (None: the checkpoint's)."""
    local_files_only: bool = False
    """Never touch the network when loading (set HF_HUB_OFFLINE=1 for the same effect)."""
    attn_implementation: str = "sdpa"
    """transformers attention implementation (sdpa, eager, flash_attention_2)."""
    gradient_checkpointing: bool = False
    """Recompute activations in backward to save GPU memory when training."""
    seed: int = 0
    """Seeds the LoRA initialisation."""
    inference_batch_size: int = 8
    """Rows per forward pass in generate and features."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_modules", tuple(self.target_modules))
        if not self.model:
            raise ConfigError("model must name a Qwen3-VL checkpoint directory or hub id")
        for name in ("lora_r", "lora_alpha", "max_new_tokens", "inference_batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.lora_dropout < 1:
            raise ConfigError(f"lora_dropout must be in [0, 1), got {self.lora_dropout}")
        if not self.target_modules:
            raise ConfigError("target_modules must name at least one module, e.g. q_proj")
        if self.dtype not in ("auto", "bfloat16", "float32"):
            raise ConfigError(f"dtype must be 'auto', 'bfloat16' or 'float32', got {self.dtype!r}")


def load_template(name_or_path: str) -> str:
    """The steering prompt text; it must contain ``{task}``."""
    path = Path(name_or_path)
    if not path.is_file():
        path = PROMPTS_DIR / name_or_path
    if not path.is_file():
        have = sorted(p.name for p in PROMPTS_DIR.glob("lfp_*.txt"))
        raise ConfigError(
            f"prompt template {name_or_path!r} not found (as a path or in {PROMPTS_DIR}; there: {have})"
        )
    text = path.read_text()
    if "{task}" not in text:
        raise ConfigError(f"prompt template {path} has no {{task}} placeholder; add one where the task goes")
    return text


def _resolve_device_dtype(config: Qwen3VLLFPConfig) -> tuple[torch.device, torch.dtype]:
    device = config.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if config.dtype == "float32":
        return device, torch.float32
    bf16_ok = device.type == "cuda" and torch.cuda.is_bf16_supported()
    if config.dtype == "bfloat16":
        return device, torch.bfloat16
    return device, torch.bfloat16 if bf16_ok else torch.float32


class Qwen3VLLFP(TrainsWithFit):
    """Qwen3-VL + LoRA (see the module docstring); implements ``vlasteer.language_policy.LanguagePolicy``."""

    backend = BACKEND
    train_desc = "train Qwen3-VL LFP"

    def __init__(
        self,
        config: Qwen3VLLFPConfig | None = None,
        *,
        adapter: str | Path | None = None,
        template_text: str | None = None,
    ) -> None:
        from peft import LoraConfig
        from peft import PeftModel
        from peft import get_peft_model
        from transformers import AutoConfig
        from transformers import AutoModelForImageTextToText

        self.config = config or Qwen3VLLFPConfig()
        cfg = self.config
        self.template = template_text if template_text is not None else load_template(cfg.prompt_template)
        if "{task}" not in self.template:
            raise ConfigError("the steering prompt has no {task} placeholder")
        self._device, self._dtype = _resolve_device_dtype(cfg)
        try:
            hf_config = AutoConfig.from_pretrained(cfg.model, local_files_only=cfg.local_files_only)
        except (OSError, ValueError) as err:
            raise VlasteerError(
                f"cannot load a Qwen3-VL checkpoint from {cfg.model!r}: {err}. Pass a local checkpoint directory "
                "(a hub id needs network access or a filled Hugging Face cache)"
            ) from err
        if getattr(hf_config, "model_type", None) not in MODEL_TYPES:
            raise VlasteerError(
                f"{cfg.model!r} is a {getattr(hf_config, 'model_type', '?')!r} model, not Qwen3-VL "
                f"(model_type one of {', '.join(MODEL_TYPES)})"
            )
        self.processor = build_processor(
            cfg.model,
            local_files_only=cfg.local_files_only,
            min_pixels=cfg.image_min_pixels,
            max_pixels=cfg.image_max_pixels,
        )
        self.tokenizer = self.processor.tokenizer
        base = AutoModelForImageTextToText.from_pretrained(
            cfg.model,
            dtype=self._dtype,
            local_files_only=cfg.local_files_only,
            attn_implementation=cfg.attn_implementation,
        )
        if cfg.gradient_checkpointing:
            base.gradient_checkpointing_enable()
            base.enable_input_require_grads()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            if adapter is None:
                lora = LoraConfig(
                    r=cfg.lora_r,
                    lora_alpha=cfg.lora_alpha,
                    lora_dropout=cfg.lora_dropout,
                    target_modules=list(cfg.target_modules),
                    bias="none",
                )
                self.model = get_peft_model(base, lora)
            else:
                self.model = PeftModel.from_pretrained(base, str(adapter), is_trainable=True)
        adapted = [
            n
            for n, m in self.model.named_modules()
            if hasattr(m, "lora_A") and n.endswith(cfg.target_modules)
        ]
        if not adapted:
            raise ConfigError(f"no module of {cfg.model!r} matches target_modules {list(cfg.target_modules)}")
        self.model.to(self._device).eval()
        tok = self.tokenizer
        self._im_end = tok.convert_tokens_to_ids("<|im_end|>")
        self._eos = sorted(
            {
                i
                for i in (self._im_end, tok.eos_token_id, tok.convert_tokens_to_ids("<|endoftext|>"))
                if isinstance(i, int) and i >= 0 and i != tok.unk_token_id
            }
        )
        self._pad = tok.pad_token_id if tok.pad_token_id is not None else self._eos[0]

    # -- the LanguagePolicy contract --------------------------------------------------------------

    @property
    def feature_dim(self) -> int:
        return int(self.model.get_base_model().config.text_config.hidden_size)

    @property
    def device(self) -> torch.device:
        return self._device

    def generate(self, observations: Observation, tasks: Sequence[str]) -> list[str]:
        from transformers import GenerationConfig

        agent, wrist, tasks = check_inputs(observations, tasks)
        gen = GenerationConfig(
            do_sample=False,
            max_new_tokens=self.config.max_new_tokens,
            min_new_tokens=1,  # an empty line is never a useful prompt for the VLA
            eos_token_id=self._eos,
            pad_token_id=self._pad,
        )
        out: list[str] = []
        for s in range(0, len(tasks), self.config.inference_batch_size):
            e = s + self.config.inference_batch_size
            enc = self._encode(agent[s:e], wrist[s:e], tasks[s:e], padding_side="left")
            with torch.inference_mode():
                ids = self.model.generate(**enc, generation_config=gen)
            new = ids[:, enc["input_ids"].shape[1] :]
            out += [clean_line(t) for t in self.tokenizer.batch_decode(new, skip_special_tokens=True)]
        return out

    def features(self, observations: Observation, tasks: Sequence[str]) -> np.ndarray:
        agent, wrist, tasks = check_inputs(observations, tasks)
        parts = [np.zeros((0, self.feature_dim), np.float32)]
        for s in range(0, len(tasks), self.config.inference_batch_size):
            e = s + self.config.inference_batch_size
            enc = self._encode(agent[s:e], wrist[s:e], tasks[s:e], padding_side="left")
            with torch.inference_mode():
                out = self.model(**enc, output_hidden_states=True, use_cache=False, logits_to_keep=1)
            parts.append(out.hidden_states[-1][:, -1].float().cpu().numpy())
        return np.concatenate(parts).astype(np.float32)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(path / ADAPTER_DIR, ignore_errors=True)
        self.model.save_pretrained(str(path / ADAPTER_DIR))
        (path / PROMPT_FILE).write_text(self.template)
        model = self.config.model
        if Path(model).is_dir():  # a local base must stay findable from anywhere
            model = str(Path(model).resolve())
        write_manifest(path, BACKEND, config=asdict(replace(self.config, model=model)))
        return path

    @classmethod
    def load(cls, path: str | Path, **overrides: Any) -> Qwen3VLLFP:
        path = Path(path)
        manifest = read_manifest(path, BACKEND)
        fields = dict(manifest["config"])
        unknown = set(overrides) - set(fields)
        if unknown:
            raise ConfigError(f"unknown Qwen3-VL LFP settings {sorted(unknown)}; valid: {sorted(fields)}")
        fields.update(overrides)
        return cls(
            Qwen3VLLFPConfig(**fields),
            adapter=path / ADAPTER_DIR,
            template_text=(path / PROMPT_FILE).read_text(),
        )

    # -- what the shared training loop needs (lfp_training.Trainable) --------------------------

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.model.parameters() if p.requires_grad]

    def set_training(self, training: bool) -> None:
        self.model.train(training)

    def trainable_state(self) -> dict[str, torch.Tensor]:
        return {n: p for n, p in self.model.named_parameters() if p.requires_grad}

    def load_trainable_state(self, state: Mapping[str, torch.Tensor]) -> None:
        own = self.trainable_state()
        if set(state) != set(own):
            raise VlasteerError(
                "the checkpoint's LoRA tensors do not match this model's (different base model or LoRA settings); "
                "resume with the same configuration or start a fresh output directory"
            )
        with torch.no_grad():
            for name, p in own.items():
                p.copy_(state[name].to(p.device, p.dtype))

    def loss(
        self, observations: Observation, tasks: Sequence[str], targets: Sequence[str]
    ) -> tuple[torch.Tensor, int]:
        agent, wrist, tasks = check_inputs(observations, tasks)
        enc = self._encode(agent, wrist, tasks, padding_side="right")
        prompt_len = enc["attention_mask"].sum(1).tolist()
        answers = [
            self.tokenizer(clean_line(t), add_special_tokens=False)["input_ids"] + [self._im_end]
            for t in targets
        ]
        T = max(p + len(a) for p, a in zip(prompt_len, answers, strict=True))
        B = len(answers)
        ids = torch.full((B, T), self._pad, dtype=torch.long)
        mask = torch.zeros((B, T), dtype=torch.long)
        types = torch.zeros((B, T), dtype=enc["mm_token_type_ids"].dtype)
        labels = torch.full((B, T), IGNORE, dtype=torch.long)
        for i, (p, a) in enumerate(zip(prompt_len, answers, strict=True)):
            ids[i, :p] = enc["input_ids"][i, :p].cpu()
            ids[i, p : p + len(a)] = torch.tensor(a)
            mask[i, : p + len(a)] = 1
            types[i, :p] = enc["mm_token_type_ids"][i, :p].cpu()
            labels[i, p : p + len(a)] = torch.tensor(a)  # the answer only: prompt and images carry no loss
        out = self.model(
            input_ids=ids.to(self._device),
            attention_mask=mask.to(self._device),
            mm_token_type_ids=types.to(self._device),
            pixel_values=enc["pixel_values"],
            image_grid_thw=enc["image_grid_thw"],
            use_cache=False,
        )
        logits = out.logits[:, :-1].float()
        labels = labels[:, 1:].to(self._device)
        n = int(labels.ne(IGNORE).sum())
        return F.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=IGNORE
        ), n

    # -- internals ---------------------------------------------------------------------------------

    def prompt_text(self, task: str) -> str:
        """The chat-formatted prompt for one row (image placeholders not yet expanded)."""
        messages = [
            {
                "role": "user",
                "content": [
                    {"type": "image"},
                    {"type": "image"},
                    {"type": "text", "text": self.template.replace("{task}", clean_line(task)).strip()},
                ],
            }
        ]
        return self.processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)

    def _encode(
        self, agent: np.ndarray, wrist: np.ndarray, tasks: list[str], padding_side: str
    ) -> dict[str, torch.Tensor]:
        self.tokenizer.padding_side = padding_side
        enc = self.processor(
            text=[self.prompt_text(t) for t in tasks],
            images=[[a, w] for a, w in zip(agent, wrist, strict=True)],
            return_tensors="pt",
            padding=True,
        )
        enc = {k: v.to(self._device) for k, v in enc.items()}
        if "pixel_values" in enc:
            enc["pixel_values"] = enc["pixel_values"].to(self._dtype)
        return enc
