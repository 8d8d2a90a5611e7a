"""DoeConfig: every hyper-parameter of a DoeWorldModel, saved as the `doe` section of config.json.

Presets: `builtin()` (the shipped compact model), `tiny()` (tests) and `doe1()` (the Chameleon-layout
Doe-1 / Lumina-mGPT setting, filled from an HF folder by `DoeWorldModel.from_pretrained`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from doe_ros.errors import check_known, from_known
from doe_ros.model.action import ActionConfig
from doe_ros.model.decode import VALUE_TOP_P
from doe_ros.model.transformer import TransformerConfig
from doe_ros.model.vocab import VocabLayout, compact_layout
from doe_ros.model.vq import VQConfig

PLAN_ENCODINGS = ("per_step", "cumulative")
LAYOUTS = ("compact", "chameleon")


@dataclass(frozen=True)
class Prompts:
    """The user-turn strings of the Doe-1 conversation (Doe's dataset/prompt.json)."""

    first_image: str = "Draw image in front of a vehicle."
    next_image: str = "Draw the image of the next frame."
    describe: str = "Summarize what the image shows."
    action: str = "What should be the next move?"
    plan: str = "Give the next 6 plans."

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for config.json."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Prompts:
        """Inverse of `to_dict`."""
        return from_known(cls, d, "prompts")


@dataclass(frozen=True)
class SamplingConfig:
    """Per-modality decoding (Doe-1's configs/nusc.py intended values; temperature 0 = greedy).

    Plans are always deterministic (argmax, or the nucleus mean with `plan_value_mean`). Every call samples
    from a generator seeded with `seed`, the frame's stamp and the task, so the same inputs give the same
    outputs (replays stay deterministic) while different frames draw independently.
    """

    describe_temperature: float = 0.3
    describe_top_k: int = 3
    answer_temperature: float = 0.5   # answers to questions
    answer_top_k: int = 5
    # the action in words before a reasoned plan: Doe-1 samples it like an answer; a config.json without
    # these keys (written before they existed) takes the answer's values
    action_temperature: float = 0.5
    action_top_k: int = 5
    image_temperature: float = 0.5
    image_top_k: int = 200
    cfg_scale: float = 3.0            # Lumina-mGPT's default guidance; 1.0 skips the unconditional branch
    max_text_tokens: int = 96
    # plans: each bin is the nucleus mean of the model's distribution (decode.nucleus_mean_id), not the
    # argmax (Doe-1); both are deterministic
    plan_value_mean: bool = False
    plan_top_p: float = VALUE_TOP_P   # ... the mass of that nucleus (0: the argmax)
    seed: int = 0
    # text turns verify drafts taken from the last text of the same turn (the previous frame's description,
    # the last answer to the same question) several tokens per forward pass: the same text
    # (decode.generate_text_drafted), fewer passes
    draft_text: bool = True
    # plans: waypoint 1's y and yaw drafted from the last plan and checked in the masks' pass
    # (decode.decode_plan(draft=...)): the same plan, one forward pass instead of three when the guess holds
    draft_plan: bool = True
    # imagination sees only the newest `imagine_frames` frames, encoded afresh from BOS as the imagine task's
    # training examples hold them (0: the whole live context of history_frames)
    imagine_frames: int = 0
    # ... and so does every later imagined frame: the newest `imagine_frames` frames, real or imagined, afresh
    # (off: the later frames follow the first in its context, which grows by one frame a step)
    imagine_sliding: bool = False
    # persistence prior of imagined frames: each cell's score of the code the newest frame (real, then each
    # imagined one) holds there is raised by this much, after guidance (decode.ImageGrammar); 0: off
    image_keep_bias: float = 0.0
    # unguided imagination (cfg_scale 1) drafts each cell's code from the newest frame and checks several a
    # pass (decode.generate_image_drafted): the same frames, fewer passes
    draft_image: bool = True
    # answers see only the newest `answer_frames` frames (then the frame's description and the question),
    # encoded afresh from BOS as the QA tasks' training examples hold them (0: the whole live context)
    answer_frames: int = 0

    def __post_init__(self) -> None:
        for name in ("imagine_frames", "answer_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"sampling.{name} must be >= 0 (0: every history frame), got {getattr(self, name)}")
        if not self.image_keep_bias >= 0:
            raise ValueError(f"sampling.image_keep_bias must be >= 0 (0: off), got {self.image_keep_bias}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for config.json."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SamplingConfig:
        """Inverse of `to_dict`; the action's settings default to the answer's when absent (older files)."""
        d = dict(d)
        for name in ("temperature", "top_k"):
            if f"answer_{name}" in d:
                d.setdefault(f"action_{name}", d[f"answer_{name}"])
        return from_known(cls, d, "sampling")


@dataclass(frozen=True)
class DoeConfig:
    """All hyper-parameters of a Doe world model: vocabulary, image size, components, format, decoding."""

    name: str = "builtin"
    layout: VocabLayout = field(default_factory=lambda: compact_layout(1024, 2048, pad_to=64))
    image_width: int = 128
    image_height: int = 72
    size_token_unit: int = 1          # latent rows per size-token step (Lumina: 2, it counts 32-px grids)
    vq: VQConfig = field(default_factory=VQConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    text_vocab_size: int = 2048       # BPE size of a trained text tokenizer (compact layout)
    plan_encoding: str = "per_step"   # "per_step": each block is the motion from the previous waypoint
    horizon: int = 6                  # waypoints per plan (p)
    step_s: float = 0.5               # time between waypoints and between frames
    history_frames: int = 5           # frames kept in the context, the latest included
    action_loss_weight: float = 5.0   # paper 4.1: action tokens weigh x5
    z_loss_weight: float = 1e-5       # paper 4.1 / Lumina-mGPT
    prompts: Prompts = field(default_factory=Prompts)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    # RoPE tables are fp32: past this absolute position a stream re-encodes its kept frames from BOS
    rebuild_position: int = 16384

    def __post_init__(self) -> None:
        if self.plan_encoding not in PLAN_ENCODINGS:
            raise ValueError(f"plan_encoding must be one of {PLAN_ENCODINGS}, got {self.plan_encoding!r}")
        if self.layout.name not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout.name!r}")
        if self.transformer.vocab_size < self.layout.size:
            raise ValueError(f"transformer vocab_size {self.transformer.vocab_size} < layout size {self.layout.size}")
        if self.action.horizon != self.horizon or self.horizon - 1 > self.layout.mask_count:
            raise ValueError(f"horizon {self.horizon}: action.horizon is {self.action.horizon} and the layout has "
                             f"{self.layout.mask_count} mask ids (need horizon - 1)")
        if self.history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {self.history_frames}")

    # ------------------------------------------------------------------ derived
    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) of the VQ latent grid for the model's input size."""
        f = self.vq.downsample
        return self.image_height // f, self.image_width // f

    def image_block_len(self) -> int:
        """Tokens of one image block: BOI, 2 size tokens, h rows of w codes + newline, EOI."""
        h, w = self.grid
        return 4 + h * (w + 1)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly nested dict."""
        d: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = v.to_dict() if hasattr(v, "to_dict") else v
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DoeConfig:
        """Inverse of `to_dict`; unknown keys are a UserError."""
        d = dict(d)
        check_known(cls, d, "doe config")
        nested = {"layout": VocabLayout, "vq": VQConfig, "transformer": TransformerConfig,
                  "action": ActionConfig, "prompts": Prompts, "sampling": SamplingConfig}
        for key, kind in nested.items():
            if key in d:
                d[key] = kind.from_dict(d[key])
        return cls(**d)

    # ------------------------------------------------------------------ presets
    @classmethod
    def builtin(cls) -> DoeConfig:
        """The shipped model: 128x72 input, /8 VQ with 1024 codes (16x9 grid), ~2k BPE, 256-wide x 6 layers.

        Sized by measurement for training and running on 2 CPU cores (see models/doe_builtin/MODEL.md): 8.7M
        transformer parameters train at ~1600 tokens/s there (384 x 8 = 20M: ~1100 tokens/s).
        """
        layout = compact_layout(n_image_codes=1024, n_text=2048, n_size_tokens=64, pad_to=64)
        return cls(
            name="builtin",
            layout=layout,
            image_width=128,
            image_height=72,
            vq=VQConfig.builtin(),
            transformer=TransformerConfig(
                vocab_size=layout.size, hidden_size=256, intermediate_size=704, num_hidden_layers=6,
                num_attention_heads=4, max_position_embeddings=2048),
            text_vocab_size=2048,
            plan_encoding="per_step",
            # Doe samples images from the top 200 of 8192 codes; a 1024-code book gets 64 (a proportional 25
            # makes small codebooks collapse onto a few flat textures)
            # plans decode each bin as the mean of its 30% nucleus: chosen on the validation split val-v1
            # (L2 at 3 s 1.74 m; the argmax 1.89 m, a 90% nucleus 2.69 m: its far tail of low speeds pulled
            # plans short), see MODEL.md "Decoding of plan values"
            # answers and the action in words are greedy, descriptions sampled at 0.3 (Doe-1's), chosen on val-v1:
            # greedy answers BLEU-4 0.407 vs 0.322 sampled at 0.5; a greedy action 63.5 vs 62.3% right and the
            # reasoned plan after it L2 3 s 2.02 vs 2.08 m; greedy descriptions made that plan worse (MODEL.md)
            # imagination on the newest 2 frames, as the imagine task trains (TaskFrames.imagine 3: 2 context
            # frames + the drawn one); chosen on val-v1: +0.5 s PSNR 21.2 vs 20.6 dB on the 5 history frames;
            # guidance 2.0 (Lumina-mGPT's 3.0 before), chosen on val-v1 with 2 frames: 21.38 vs 21.11 dB
            # answers on the newest frame, as the QA tasks train (TaskFrames.qa / counterfactual 1); chosen on
            # val-v1: counterfactual keyword AP / AR 0.74 / 0.43 vs 0.35 / 0.30 on the 5 history frames, 336 vs 291
            # of 338 answers one of the narrator's sentences (2 frames: 0.34 / 0.34)
            # every later imagined frame after the newest 2 frames too (imagine_sliding); chosen on val-v1: +1.5 s
            # PSNR 21.44 vs 21.02 dB (copy-last 21.62), SSIM 0.790 vs 0.770; +0.5 s the same frames
            # a persistence prior of 2.0 on each cell's code in the newest frame (image_keep_bias), chosen on
            # val-v1 as the bias whose frames change as much as the real ones at +1.5 s: +0.5 s PSNR 21.94 vs
            # 21.37 dB, +1.5 s 21.50 vs 21.19 dB; with it guidance no longer helps (1.0: 21.99 / 21.55 dB, one
            # branch), and 2.0 is the unguided teacher-forced likelihood optimum (MODEL.md "Persistence prior")
            sampling=SamplingConfig(image_top_k=64, cfg_scale=1.0, plan_value_mean=True, plan_top_p=0.3,
                                    answer_temperature=0.0, action_temperature=0.0, imagine_frames=2,
                                    imagine_sliding=True, answer_frames=1, image_keep_bias=2.0),
        )

    @classmethod
    def tiny(cls) -> DoeConfig:
        """For tests: 64x32 input, /8 VQ with 64 codes (8x4 grid), 320 BPE ids, 64 wide x 2 layers."""
        layout = compact_layout(n_image_codes=64, n_text=320, n_size_tokens=16, pad_to=8)
        return cls(
            name="tiny",
            layout=layout,
            image_width=64,
            image_height=32,
            vq=VQConfig(ch=32, ch_mult=(1, 1, 1, 1), num_res_blocks=1, z_channels=16, embed_dim=16,
                        n_embed=64, resolution=64),
            transformer=TransformerConfig(
                vocab_size=layout.size, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                num_attention_heads=4, max_position_embeddings=512),
            text_vocab_size=320,
            sampling=SamplingConfig(image_top_k=16, max_text_tokens=12),
        )

    @classmethod
    def doe1(cls, layout: VocabLayout, transformer: TransformerConfig, vq: VQConfig) -> DoeConfig:
        """The Doe-1 / Lumina-mGPT setting: Chameleon layout, 672x384 (42x24 latent, /16), cumulative plans."""
        return cls(
            name="doe1",
            layout=layout,
            image_width=672,
            image_height=384,
            size_token_unit=2,  # Lumina's size tokens count 32-px grids = 2x2 latents
            vq=vq,
            transformer=transformer,
            text_vocab_size=0,
            plan_encoding="cumulative",
            rebuild_position=max(4 * transformer.max_position_embeddings, 16384),
        )

    def with_changes(self, **changes: Any) -> DoeConfig:
        """A copy with some fields replaced (the dataclass is frozen)."""
        return replace(self, **changes)
