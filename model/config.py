"""Model configuration: one frozen dataclass, named presets, checked overrides.

`PRESETS` is the one place sizes are named (`"tsdit-s"`, `"tsdit-b"`, `"tsdit-tiny"`); the keys double as
the choices of any command line. `config_from_dict()` rebuilds a config from a plain dict (YAML, a
checkpoint) and rejects unknown keys.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from model.scene import STEP_S, T_FUTURE, T_HISTORY


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that builds a TSDiT network and its losses (saved inside every checkpoint).

    Attributes are commented one per line below; sizes use the axis vocabulary of `model/scene.py`.
    """

    # ---- sizes -------------------------------------------------------------------------------
    d_model: int = 64  # hidden width D of every token (agents, lanes, signals)
    heads: int = 4  # attention heads (d_model must divide by it)
    mlp_ratio: float = 2.0  # width of each block's MLP relative to d_model
    n_agent_layers: int = 1  # Other Agent Former layers (each: self over predicted + cross to others)
    n_map_layers: int = 1  # HD Map Former layers (each: agent self, cross to lanes, cross to signals)
    n_dit_blocks: int = 2  # DiT blocks of the latent denoiser
    d_denoiser: int = 64  # width of the DiT denoiser (runs once per sampling step: keep it light)
    n_decoder_layers: int = 1  # attention blocks of the trajectory decoder
    d_lane_point: int = 32  # width of the per-point MLP of the lane polyline encoder
    # ---- local attention ---------------------------------------------------------------------
    k_agents: int = 16  # nearest agents each agent attends to (itself included)
    k_lanes: int = 32  # nearest lane pieces (by centroid) each agent attends to
    k_signals: int = 8  # nearest signal stop lines each agent attends to
    # > 0: of its k_signals nearest, an agent attends only to the stop lines on its path: at most this
    # far (m) to either side of its heading line and no more than SIGNAL_BEHIND_M behind it (a
    # crossing road's lines are left out); 0: all k_signals nearest
    signal_corridor_m: float = 0.0
    # True: an agent whose scene gives its own stop line (`SceneTensors.agent_signal`: the link at the
    # end of its lane towards the next edge of its route) attends to that stop line alone, and one
    # given none attends to no stop line; agents not given one (OWN_SIGNAL_UNKNOWN, or no field)
    # attend to their k_signals nearest as before. No weights are added: a checkpoint trained without
    # it can be fine-tuned with it.
    own_signal: bool = False
    # True: each predicted agent whose scene gives its route ahead (`SceneTensors.agent_route`) reads
    # it: the points, in the agent's frame, are embedded by `encoder.RouteEncoder` and added to its
    # token. The embedding's last layer starts at zero, so a checkpoint trained without it can be
    # fine-tuned with it and starts out driving as before.
    route_ahead: bool = False
    k_denoiser: int = 8  # nearest agents each agent attends to inside the denoiser (<= k_agents)
    knn_chunk: int = 1024  # queries per chunk of the neighbour search (bounds its memory)
    rel_scale_m: float = 20.0  # relative offsets are divided by this before their embedding (m)
    # ---- diffusion over the action latent ----------------------------------------------------
    latent_dim: int = 8  # size of each agent's future-action latent z
    diffusion_train_steps: int = 100  # DDPM steps of the noise schedule
    sampling_steps: int = 4  # DDIM steps at inference (eta = 0, deterministic given the start noise)
    # the sampler's start noise is drawn times this at inference (1: the learned distribution; below 1 a
    # colder draw, nearer the latent's centre; 0: one deterministic future per scene)
    start_noise_scale: float = 1.0
    beta_start: float = 1e-4  # first beta of the linear schedule
    beta_end: float = 0.02  # last beta of the linear schedule (scaled to diffusion_train_steps)
    latent_clip: float = 4.0  # clip of the predicted clean latent while sampling (0: none)
    latent_noise_std: float = 0.1  # noise added to the encoder's z before the decoder (training only)
    # ---- ablation switches (paper Table 2) ---------------------------------------------------
    use_embedding_block: bool = True  # pose/feature embedding + temporal encoder; False: one linear
    use_other_agent_former: bool = True  # the Other Agent Former
    use_map_former: bool = True  # the HD Map Former (lanes and signals)
    use_decoder_attention: bool = True  # self-attention in the trajectory decoder; False: MLP only
    use_diffusion: bool = True  # the action latent from diffusion; False: z = 0
    # ---- losses ------------------------------------------------------------------------------
    w_diffusion: float = 1.0  # weight of the noise-prediction MSE
    w_ade: float = 1.0  # weight of the time-weighted ADE (m)
    w_fde: float = 0.5  # weight of the FDE at each agent's last valid future step (m)
    w_virtual: float = 0.5  # weight of the Huber loss to the cubic "virtual trajectory" (m)
    w_prior: float = 1.0  # weight of ADE + w_fde * FDE decoded from the prior's own latent estimate (m)
    residual_cv: bool = True  # the decoder predicts each step's departure from constant velocity
    w_near: float = 2.0  # weight of the ADE over the first `near_steps` steps (m)
    near_steps: int = 10  # steps of the near-term ADE (1 s at 0.1 s)
    huber_delta: float = 1.0  # Huber transition point of the virtual-trajectory loss (m)
    w_standing: float = 1.0  # weight, in the trajectory losses, of agents standing now (speed < standing_mps)
    w_start: float = 1.0  # further weight of standing agents whose ground truth moves off (> start_m)
    standing_mps: float = 0.5  # speed below which an agent counts as standing (m/s)
    start_m: float = 2.0  # ground-truth displacement over the horizon that counts as moving off (m)
    # ---- time --------------------------------------------------------------------------------
    t_history: int = T_HISTORY  # history steps including the current one
    t_future: int = T_FUTURE  # future steps predicted
    dt: float = STEP_S  # step length (s)
    # ---- runtime -----------------------------------------------------------------------------
    device: str = "cpu"  # "cpu" or "cuda": where the model is built and generate() runs
    bf16_inference: bool = False  # bf16 autocast inside generate() on CPU

    def __post_init__(self) -> None:
        if self.d_model % self.heads or self.d_denoiser % self.heads:
            raise ValueError(
                f"d_model {self.d_model} / d_denoiser {self.d_denoiser} not divisible by heads {self.heads}"
            )
        if not 1 <= self.sampling_steps <= self.diffusion_train_steps:
            raise ValueError(
                f"sampling_steps {self.sampling_steps} outside 1..diffusion_train_steps "
                f"{self.diffusion_train_steps}"
            )
        if not 0.0 <= self.start_noise_scale <= 1.0:
            raise ValueError(f"start_noise_scale {self.start_noise_scale} outside 0..1")
        if self.t_history < 2 or self.t_future < 1:
            raise ValueError(f"t_history {self.t_history} (>= 2) / t_future {self.t_future} (>= 1)")
        if min(self.k_agents, self.k_lanes, self.k_signals, self.k_denoiser) < 1:
            raise ValueError("k_agents, k_lanes, k_signals and k_denoiser must be >= 1")
        if not self.signal_corridor_m >= 0.0:
            raise ValueError(f"signal_corridor_m {self.signal_corridor_m}: expected >= 0")
        if self.k_denoiser > self.k_agents:
            raise ValueError(f"k_denoiser {self.k_denoiser} > k_agents {self.k_agents}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device {self.device!r}: expected 'cpu' or 'cuda'")

    def replace(self, **overrides: Any) -> ModelConfig:
        """A copy with `overrides` applied; unknown keys raise ValueError."""
        return config_from_dict(overrides, base=self)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field (what a checkpoint stores)."""
        return dataclasses.asdict(self)


def config_from_dict(d: Mapping[str, Any], base: ModelConfig | None = None) -> ModelConfig:
    """Build a config from `d` on top of `base` (default: the dataclass defaults).

    Unknown keys raise ValueError naming them; values are coerced to the field's type (an int where a
    float is expected is fine, a string where a number is expected is not).
    """
    base = base if base is not None else ModelConfig()
    fields = {f.name: f for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"unknown ModelConfig keys {unknown}; known: {sorted(fields)}")
    clean: dict[str, Any] = {}
    for key, value in d.items():
        want = type(getattr(base, key))
        if want is bool and not isinstance(value, bool):
            raise ValueError(f"ModelConfig.{key}: expected bool, got {value!r}")
        if want is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"ModelConfig.{key}: expected int, got {value!r}")
        if want is float and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"ModelConfig.{key}: expected float, got {value!r}")
        if want is str and not isinstance(value, str):
            raise ValueError(f"ModelConfig.{key}: expected str, got {value!r}")
        clean[key] = want(value)
    return dataclasses.replace(base, **clean)


# Named sizes. tsdit-s serves 500 agents at 10 Hz on 2 CPU cores; tsdit-b is for a GPU; tsdit-tiny is
# for tests.
PRESETS: dict[str, ModelConfig] = {
    "tsdit-s": ModelConfig(
        d_model=64, heads=4, n_agent_layers=1, n_map_layers=1, n_dit_blocks=2, n_decoder_layers=1,
        d_denoiser=64, k_agents=16, k_lanes=32, k_signals=8, latent_dim=8, sampling_steps=3,
    ),
    "tsdit-b": ModelConfig(
        d_model=256, heads=8, mlp_ratio=4.0, n_agent_layers=2, n_map_layers=3, n_dit_blocks=4,
        n_decoder_layers=2, d_denoiser=256, d_lane_point=64, k_agents=32, k_lanes=64, k_signals=8, k_denoiser=16, latent_dim=16,
        sampling_steps=10, device="cuda",
    ),
    "tsdit-tiny": ModelConfig(
        d_model=32, heads=2, n_agent_layers=1, n_map_layers=1, n_dit_blocks=1, n_decoder_layers=1,
        d_denoiser=32, d_lane_point=16, k_agents=8, k_denoiser=8, k_lanes=8, k_signals=4, latent_dim=4, diffusion_train_steps=20,
        sampling_steps=4, t_future=20,
    ),
}  # fmt: skip


def preset(name: str, **overrides: Any) -> ModelConfig:
    """The preset `name` with checked overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides)


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Normalisation statistics, saved with the weights (a registered buffer of TSDiT holds them).

    Attributes:
        delta_scale_m: typical per-step displacement (m), i.e. typical speed * dt; outputs are
            predicted as deltas divided by this.
        speed_scale_mps: typical speed (m/s) dividing speeds in the input features.
    """

    delta_scale_m: float = 1.0  # typical speed (10 m/s) * 0.1 s
    speed_scale_mps: float = 10.0  # typical speed (m/s)

    def to_list(self) -> list[float]:
        return [self.delta_scale_m, self.speed_scale_mps]

    @staticmethod
    def from_list(values: list[float]) -> NormStats:
        if len(values) != 2:
            raise ValueError(f"NormStats: expected 2 values, got {len(values)}")
        return NormStats(float(values[0]), float(values[1]))
