"""The accelerated inference engine: a clip step by step through encode, prefill, decode and action.

Each FlashDrive technique is a switch over the same pipeline and the same interface:

  streaming       encode only each view's newest frame and reuse the clip's KV cache (``StreamingState``)
  speculative     DFlash draft-and-verify CoC decoding (``speculative_decode``; lossless against greedy)
  adaptive_steps  flow matching on ``adaptive.num_steps`` Euler steps, reusing the velocity on
                  ``adaptive.reuse`` (the paper: 8 steps, steps 3-6 reuse step 2's velocity)
  fused           one QKV and one gate/up matmul per decoder layer (``fuse_projections``)
  compile         ``torch.compile`` of every stage's modules; on CUDA in a CUDA-graph mode
  quant           weight quantisation of the transformer blocks (``quant.QUANT_MODES``: none, int8,
                  w4a8, w4a8_reference, w4a8_fp8, w4a8_fp8_reference), after fusing and before compiling
  guidance        Alpamayo 1.5's classifier-free guidance over the navigation text (``guidance``): the
                  prompt without its route span prefilled on a second cache (a second
                  ``StreamingState`` when streaming), the guided CoC replayed on it, the two velocities
                  blended at every Euler step with ``EngineConfig.guidance_weight``

The engine owns its model (fusing and compiling change it in place) and runs one clip at a time,
batch 1, as a car would. ``step`` returns the CoC, the trajectories and each stage's latency; stages
are timed with a device synchronisation at both ends, so on a GPU they are wall-clock per stage.
"""

from __future__ import annotations

import time
from collections.abc import Hashable
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..choices import ROW_SWITCHES as SWITCHES
from ..data.batch import BatchBuilder, VLABatch
from ..data.windows import Window
from ..model.base import Base
from ..model.checkpoint import torch_dtype
from ..model.drafter import Drafter, DrafterExport
from ..model.kv_cache import KVCache
from ..model.overlay import Overlay
from ..model.text import fuse_projections
from ..model.vla import AlpamayoVLA, UnguidedBranch
from .adaptive import AdaptiveSteps
from .decode import MAX_NEW_TOKENS, Decoded, cache_room, decode_after_prefill, new_cache
from .guidance import check_guidance, replay_coc, unguided_batch
from .predict import sample_poses
from .prefill import prefill
from .quant import QUANT_MODES, quantize
from .speculative import SpecStats, speculative_decode
from .streaming import StreamingState

STAGES = ("encode", "prefill", "decode", "action")
STAGE_RANGE = "stage:"  # + the stage: torch.profiler's name for each stage's range (scripts/bench_engine.py)


@dataclass(frozen=True)
class Switches:
    streaming: bool = False
    speculative: bool = False
    adaptive_steps: bool = False
    fused: bool = False
    compile: bool = False
    quant: str = "none"  # quant.QUANT_MODES
    guidance: bool = False

    @classmethod
    def parse(cls, d: dict) -> Switches:
        unknown = sorted(set(d) - set(SWITCHES))
        if unknown:
            raise ValueError(f"engine switches: unknown {unknown}; expected any of {list(SWITCHES)}")
        quant = str(d.get("quant") or "none")
        if quant not in QUANT_MODES:
            raise ValueError(f"engine switches: quant={quant!r}; expected one of {', '.join(QUANT_MODES)}")
        return cls(**{k: bool(v) for k, v in d.items() if k != "quant"}, quant=quant)

    def label(self) -> str:
        on = [s for s in SWITCHES if s != "quant" and getattr(self, s)]
        on += [self.quant] if self.quant != "none" else []
        return "+".join(on) if on else "baseline"


@dataclass
class EngineConfig:
    max_new_tokens: int = MAX_NEW_TOKENS
    num_steps: int | None = None  # plain Euler steps (None: the model's diffusion.num_inference_steps)
    adaptive: AdaptiveSteps = field(default_factory=AdaptiveSteps)
    compile_mode: str = "auto"  # auto: max-autotune (CUDA graphs) on CUDA, default on CPU
    quant_group_size: int = 32  # input channels per 4-bit weight scale (w4a8)
    # compiled rows: the decode cache is read at its length rounded up to this many slots (padding
    # masked), so the compiled decoders record one CUDA graph per bucket, not one per cache length
    cache_bucket: int = 32
    temperature: float = 0.0  # speculative decoding is greedy; sampling only without it
    top_p: float = 1.0
    guidance_weight: float | None = None  # a guidance row's w; None: config.json's inference_guidance_weight
    noise_temperature: float = 1.0  # the flow's start is noise * this (Alpamayo 1.5's diffusion temperature)


DEFAULT_SESSION = "clip"  # the session of a caller that streams one clip at a time


@dataclass
class Session:
    """One clip's streaming states: the prompt's and, on a guidance row, the unguided prompt's. The
    decode caches are the engine's, shared by its sessions: a step fills them afresh."""

    state: StreamingState | None
    unguided: StreamingState | None

    @property
    def steps(self) -> int:
        """Windows streamed since the clip's full prefill (0: the next step is one)."""
        return self.state.steps if self.state is not None else 0

    def reset(self) -> None:
        for state in (self.state, self.unguided):
            if state is not None:
                state.reset()


@dataclass
class StepOutput:
    coc: list[int]
    xyz: Tensor  # [K, 64, 3] in the ego frame at t0
    latency: dict[str, float]  # seconds per stage
    decoded_tokens: int  # CoC tokens + <|cot_end|> + <|traj_future_start|>
    spec: SpecStats | None = None
    rot: Tensor | None = None  # [K, 64, 3, 3] the action space's rotations of xyz's poses


def engine_dtype(name: str | None, device: str | torch.device, fallback: str = "float32") -> torch.dtype:
    """The engine's dtype: ``auto`` (or None) is bfloat16 on CUDA, the release's dtype, and ``fallback``
    elsewhere (float32: bf16 matmuls on a CPU are slow and its bf16 error is what a GPU would see)."""
    if name in (None, "auto"):
        name = "bfloat16" if torch.device(device).type == "cuda" else fallback
    try:
        value = torch_dtype(name)
    except ValueError:
        value = None
    if value is None or not value.is_floating_point:
        raise ValueError(f"engine.dtype={name!r}: expected auto, float32, bfloat16 or float16")
    return value


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Engine:
    def __init__(
        self,
        model: AlpamayoVLA,
        builder: BatchBuilder,
        switches: Switches = Switches(),
        cfg: EngineConfig | None = None,
        drafter: Drafter | None = None,
    ) -> None:
        self.model, self.switches = model.eval(), switches
        self.device = next(model.parameters()).device
        self.builder = builder.on(self.device)  # on CUDA: pixels through pinned memory, copied async
        self.cfg = cfg or EngineConfig()
        if switches.speculative:
            if drafter is None:
                raise ValueError("engine: speculative=True needs a drafter (a `drafter` job export)")
            if self.cfg.temperature > 0:
                raise ValueError("engine: speculative decoding is greedy; set temperature=0")
        self.drafter = drafter.eval() if drafter is not None else None
        self.reuse = self.cfg.adaptive.schedule() if switches.adaptive_steps else None
        self.num_steps = self.cfg.adaptive.num_steps if switches.adaptive_steps else self.cfg.num_steps
        if switches.fused:
            fuse_projections(model)
            if self.drafter is not None:
                fuse_projections(self.drafter)
        quantize(model, switches.quant, self.cfg.quant_group_size)
        if switches.compile:
            self._compile()
        if switches.guidance:
            check_guidance(model)
        # every session's streaming caches are static (CUDA graphs replay over their buffers) and drawn
        # from one pool: an ended session's buffers go to the next one instead of new graphs over new ones
        self._pool: list[KVCache] = []
        self._sessions: dict[Hashable, Session] = {}
        block = self.drafter.cfg.block_size if switches.speculative else 0
        self.room = cache_room(model, self.cfg.max_new_tokens, block)
        self._caches: dict[str, KVCache] = {}  # the clip's decode caches (guided, unguided), reused
        self.latency: dict[str, float] = {}

    @classmethod
    def load(
        cls,
        base: Base,
        switches: Switches = Switches(),
        cfg: EngineConfig | None = None,
        *,
        streaming_ft: Overlay | None = None,
        drafter: DrafterExport | None = None,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype | None = None,
    ) -> Engine:
        """An engine over a resolved base (``Base.resolve``; its tokenizer), a ``streaming_ft`` overlay
        on its expert and a ``drafter`` export for speculative decoding, both already checked against
        the base (``Base.check_overlay``, ``Base.check_drafter``), so nothing is checked twice. Every
        weight is read straight into ``dtype`` (``engine_dtype``) on ``device``: no fp32 copy of the
        model."""
        dtype = engine_dtype(dtype, device) if not isinstance(dtype, torch.dtype) else dtype
        tokenizer = base.tokenizer()  # before any weight is read
        model = base.load(overlay=streaming_ft, dtype=dtype, device=device)
        d = drafter.load(device=device, dtype=dtype) if drafter is not None else None
        return cls(model, BatchBuilder(model, tokenizer), switches, cfg, d)

    def _compile(self) -> None:
        mode = self.cfg.compile_mode
        if mode == "auto":
            mode = "max-autotune" if self.device.type == "cuda" else "default"
        # one code object (TextModel._layers) serves the full and streaming prefill, decode, verify and
        # the expert, each its own graph: dynamo's default of 8 per code object would fall back to eager
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
        decoders = (self.model.vlm.model.language_model, self.model.expert)
        for part in self.compiled_parts():
            if any(part is d for d in decoders):
                # their layers only, dynamic: one dynamo graph over the cache's buckets, each bucket
                # (and token count) its own CUDA graph; the cache's bookkeeping stays eager
                part.compile_layers(mode=mode, dynamic=True)
            else:
                part.compile(mode=mode)

    def compiled_parts(self) -> list[torch.nn.Module]:
        """The modules ``compile`` compiles, each its own graph (CUDA graphs on CUDA): the vision tower,
        the language model and the expert (their decoder layers: ``TextModel.compile_layers``), the
        action projections and the drafter."""
        m = self.model
        parts = [
            m.vlm.model.visual,
            m.vlm.model.language_model,
            m.expert,
            m.action_in_proj,
            m.action_out_proj,
        ]
        return parts + ([self.drafter] if self.drafter is not None else [])

    def session(self, key: Hashable = DEFAULT_SESSION) -> Session:
        """The streaming session ``key`` (a clip; an AlpaSim simulation), opened on first use. A row that
        does not stream keeps nothing from step to step: its sessions hold no state."""
        if not self.switches.streaming:
            return Session(None, None)
        found = self._sessions.get(key)
        if found is None:
            # the unguided prompt has its own stream: its slots are fixed by its own first window
            unguided = self._stream() if self.switches.guidance else None
            found = self._sessions[key] = Session(self._stream(), unguided)
        return found

    def _stream(self) -> StreamingState:
        return StreamingState(self.model, static=True, pool=self._pool)

    def reset(self, key: Hashable = DEFAULT_SESSION) -> None:
        """Start a new clip in session ``key``: its next step is a full prefill."""
        self.session(key).reset()

    def end_session(self, key: Hashable) -> None:
        """Close session ``key``, its caches back to the pool (a session never opened is no error)."""
        found = self._sessions.pop(key, None)
        if found is not None:
            found.reset()

    @property
    def sessions(self) -> list[Hashable]:
        """The open sessions."""
        return list(self._sessions)

    def _clip_cache(self, prompt_len: int, which: str = "guided") -> KVCache:
        """The decode cache for a prompt of ``prompt_len`` tokens: preallocated once and cleared each
        step (a clip's prompts have one length), so its buffers keep their addresses."""
        cap = prompt_len + self.room
        cache = self._caches.get(which)
        if cache is None or cache.capacity != cap:
            bucket = self.cfg.cache_bucket if self.switches.compile else None  # eager: exact lengths
            cache = self._caches[which] = new_cache(self.model, prompt_len, self.room, batch=1, bucket=bucket)
        cache.clear()
        return cache

    @contextmanager
    def _stage(self, name: str):
        _sync(self.device)
        t = time.perf_counter()
        with torch.profiler.record_function(f"{STAGE_RANGE}{name}"):  # a profiler's per-stage range
            yield
        _sync(self.device)
        self.latency[name] = time.perf_counter() - t

    @torch.no_grad()
    def step(
        self,
        window: Window,
        noise: Tensor,
        generator: torch.Generator | None = None,
        *,
        session: Hashable = DEFAULT_SESSION,
    ) -> StepOutput:
        """One window of session ``session``'s current clip; ``noise`` [K, 64, 2] the flow-matching draws."""
        self.latency = {}
        # CUDA-graph trees: one generation per step. Without the marker every compiled call starts a
        # new generation and frees the outputs of the calls before it, which the next module still
        # reads (DeepStack features into the LM, action_in_proj -> expert -> action_out_proj); within
        # a generation a live output is never overwritten. Nothing a step returns or keeps for the next
        # one is a compiled output: the caches are static buffers allocated outside the graphs.
        torch.compiler.cudagraph_mark_step_begin()
        stream = self.session(session)
        if stream.state is not None:  # the clip's first window in full, each view's newest frame after
            batch = stream.state.batch(self.builder, [window])
            if stream.unguided is not None and stream.state.steps == 0:
                stream.unguided.reset()  # the guided stream started again: the batch is a full one
        else:
            batch = self.builder([window], with_coc=False)
        # cut on the host, where the batch is built: reading the ids off the device would be a sync
        unguided = unguided_batch(batch, self.model).to(self.device) if self.switches.guidance else None
        batch = batch.to(self.device)
        spec = self.switches.speculative
        with self._stage("encode"):
            images = self.model.vlm.encode_images(batch.pixel_values, batch.image_grid_thw)
        # Each stage lets go of the compiled outputs it read before the next stage's compiled calls, so
        # within the step's generation those calls start at the tree's root: a decode or verify graph is
        # recorded once per shape, not again under each history of live outputs (DeepStack features,
        # the prefill's hidden states) that came before it.
        with self._stage("prefill"):
            cache = self._clip_cache(batch.input_ids.shape[1])
            # a streaming step's keys are rotated once into the decode cache; its own stays pre-RoPE
            pre = prefill(self.model, batch, cache, stream=stream.state, images=images, hidden=spec)
            logits, ctx = pre.logits, (pre.drafter_context(self.drafter.cfg) if spec else None)
            del pre
            # the same images, read again by the prompt without its route span
            ucache = None if unguided is None else self._prefill_unguided(unguided, images, stream.unguided)
            del images
        with self._stage("decode"):
            dec, stats = self._decode(logits, ctx, cache, generator)
            branch = replay_coc(self.model, ucache, dec) if ucache is not None else None
        xyz, rot = self._act(dec, batch, noise, branch)
        tokens = len(dec.coc[0]) + 2
        return StepOutput(dec.coc[0], xyz, dict(self.latency), tokens, stats, rot)

    def _prefill_unguided(
        self, batch: VLABatch, images: tuple[Tensor, list[Tensor]], stream: StreamingState | None
    ) -> KVCache:
        """The unguided prompt's decode cache, prefilled (streamed when the row streams)."""
        cache = self._clip_cache(batch.input_ids.shape[1], "unguided")
        return prefill(self.model, batch, cache, stream=stream, images=images).cache

    def _decode(
        self, logits: Tensor, ctx: Tensor | None, cache: KVCache, generator
    ) -> tuple[Decoded, SpecStats | None]:
        n = self.cfg.max_new_tokens
        if self.switches.speculative:
            return speculative_decode(self.model, self.drafter, logits, ctx, cache, max_new_tokens=n)
        mask = torch.ones(1, cache.length, dtype=torch.bool, device=self.device)
        dec = decode_after_prefill(
            self.model,
            logits,
            cache,
            mask,
            max_new_tokens=n,
            temperature=self.cfg.temperature,
            top_p=self.cfg.top_p,
            generator=generator,
        )
        return dec, None

    def _act(
        self, dec: Decoded, batch, noise: Tensor, unguided: UnguidedBranch | None = None
    ) -> tuple[Tensor, Tensor]:
        """(positions [K, 64, 3], rotations [K, 64, 3, 3]) of the K draws."""
        noise = noise[None].to(self.device)  # [1, K, 64, 2]: the clip is a batch of one

        def draw(nz: Tensor) -> tuple[Tensor, Tensor]:
            xyz, rot = sample_poses(
                self.model,
                dec,
                batch.hist_xyz,
                batch.hist_rot,
                nz,
                self.num_steps,
                self.reuse,
                unguided=unguided,
                guidance_weight=self.cfg.guidance_weight,
                temperature=self.cfg.noise_temperature,
            )
            return xyz[0], rot[0]

        with self._stage(
            "action"
        ):  # only the first trajectory is timed: the paper's "latency with 1 trajectory"
            first = draw(noise[:, :1])
        if noise.shape[1] == 1:
            return first
        rest = draw(noise[:, 1:])
        return torch.cat([first[0], rest[0]]), torch.cat([first[1], rest[1]])
