"""DrivePI's model configuration: the vision side, the heads and the Qwen2 backbone as a sub-config.

Saved as ``config.json`` next to the weights, so a checkpoint carries everything needed to rebuild it.

Example::

    config = DrivePIConfig.from_preset("tiny")
    config.num_vision_tokens   # 400 = (100 / 5) ** 2
"""

from __future__ import annotations

from typing import Any

from transformers import AutoConfig, PreTrainedConfig, Qwen2Config
from transformers.configuration_utils import SubConfigSpec

from drivepi.clients.wire import GRID_SHAPE, MOVABLE_CLASSES

# Qwen2.5 shapes (DESIGN §2). transformers' Qwen2Config defaults are Qwen2-7B's, with rope θ 1e4 and
# untied embeddings, so every preset states tie and θ explicitly.
_LLM_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(
        hidden_size=192, num_hidden_layers=4, num_attention_heads=6, num_key_value_heads=2,
        intermediate_size=512, vocab_size=768, max_position_embeddings=2048,
    ),
    "qwen2.5-0.5b": dict(
        hidden_size=896, num_hidden_layers=24, num_attention_heads=14, num_key_value_heads=2,
        intermediate_size=4864, vocab_size=151936, max_position_embeddings=32768,
    ),
    "qwen2.5-3b": dict(
        hidden_size=2048, num_hidden_layers=36, num_attention_heads=16, num_key_value_heads=2,
        intermediate_size=11008, vocab_size=151936, max_position_embeddings=32768,
    ),
}

# The vision side grows with the backbone, but stays a BEV encoder we train ourselves.
_VISION_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(bev_channels=64, camera_channels=48, image_size=[96, 176], use_bev_skip=True,
                         use_feature_grounding=True, use_head_grounding=True, text_adapter_rank=16,
                         use_spatial_plan=True, dense_neck_blocks=4, motion_time_bins=5,
                         use_voxel_returns=True),
    "qwen2.5-0.5b": dict(bev_channels=128, camera_channels=64, image_size=[256, 704], use_bev_skip=True,
                         use_feature_grounding=True, use_head_grounding=True, text_adapter_rank=16,
                         use_spatial_plan=True, dense_neck_blocks=4, motion_time_bins=5,
                         use_voxel_returns=True),
    "qwen2.5-3b": dict(bev_channels=128, camera_channels=64, image_size=[256, 704], use_bev_skip=True,
                         use_feature_grounding=True, use_head_grounding=True, text_adapter_rank=16,
                         use_spatial_plan=True, dense_neck_blocks=4, motion_time_bins=5,
                         use_voxel_returns=True),
}

PRESETS = tuple(_LLM_PRESETS)


def qwen2_config(**overrides: Any) -> Qwen2Config:
    """A Qwen2Config with Qwen2.5's conventions (tied embeddings, rope θ 1e6) unless overridden."""
    kwargs: dict[str, Any] = dict(
        tie_word_embeddings=True,
        rope_parameters={"rope_type": "default", "rope_theta": 1_000_000.0},
        rms_norm_eps=1e-6,
        hidden_act="silu",
    )
    kwargs.update(overrides)
    return Qwen2Config(**kwargs)


class DrivePIConfig(PreTrainedConfig):
    """Configuration of a DrivePI model; ``text_config`` is the Qwen2 backbone's."""

    model_type = "drivepi"
    sub_configs_defaults = {"text_config": SubConfigSpec(config_class=Qwen2Config)}

    text_config: dict | PreTrainedConfig | None = None
    preset: str = "custom"
    # BEV feature map: bev_size × bev_size cells over the occupancy grid's x, y range.
    bev_size: int = 100
    bev_channels: int = 64
    # Spatial projector: K×K patches of the BEV map become one vision token each.
    patch_size: int = 5
    projector_heads: int = 4
    # LiDAR pillars: per-point features pooled per BEV cell, plus a (height × time-lag) histogram.
    pillar_channels: int = 32
    lidar_height_bins: int = 8
    lidar_time_bins: int = 2
    max_time_lag: float = 0.5
    # Cameras: CNN at stride 16, lift-splat over depth bins.
    image_size: list[int] | None = None  # [height, width]
    camera_channels: int = 48
    depth_min: float = 1.0
    depth_max: float = 49.0
    depth_bins: int = 24
    use_lidar: bool = True
    use_cameras: bool = True
    # Heads.
    occupancy_grid: list[int] | None = None
    num_classes: int = 17
    use_hidden_weighting: bool = False
    # One more scene token after the BEV patches: an embedding of the ego status and the driving command,
    # so text answers (the safe action, the trajectory) can read what only the planner head saw before.
    use_ego_token: bool = True
    # Give a written <OCC>(i, j, k)</OCC> the place embedding of the vision token it names (PositionGrounding).
    use_position_grounding: bool = True
    # The dense heads also read F_bev itself (a zero-initialised 1×1 conv added to F_out): a tiny LLM's
    # 192-wide token cannot carry its 5×5×64 BEV patch, so without it occupancy is as blurry as the token.
    use_bev_skip: bool = False
    # Also add to a written position's </OCC> the F_out features of its BEV cell (RoI-style, as GPT4RoI
    # feeds region features), so the text head reads what the dense heads see there. Needs grounding on.
    use_feature_grounding: bool = False
    # Ground every answer in the heads' own outputs: the occupancy and flow heads at a written position's
    # </OCC>, and at the answer slot that readout plus the plan, the command and the ego status (grounding.py).
    use_head_grounding: bool = False
    # Rank of the low-rank adapter the LLM's projections get at text positions only (0: none); the prefix
    # runs without it, so a text stage leaves every dense output exactly as it was.
    text_adapter_rank: int = 0
    # The planner's condition also reads a coarse 5×5 grid of the scene map (heads.SpatialCondition).
    use_spatial_plan: bool = False
    # Residual dilated conv blocks between F_out (+ F_bev) and the occupancy head (heads.DenseNeck).
    dense_neck_blocks: int = 0
    # The flow loss's weight on the static world's occupied voxels (agents, moving or parked, weigh 1).
    flow_static_weight: float = 0.01
    # The flow head reads the dense neck's map too (else F_out).
    flow_reads_neck: bool = False
    # The flow head also reads the LiDAR returns above the road at full resolution, one channel per time-lag
    # bin (encoder.motion_image, its heads.LidarBranch): where an object was in each sweep (0: no such input).
    motion_time_bins: int = 0
    motion_channels: int = 32
    # The occupancy head also reads the newest sweep's returns per voxel (encoder.voxel_returns, its LidarBranch).
    use_voxel_returns: bool = False
    returns_channels: int = 32
    # An object head (heads.ObjectHead): agent boxes from a centre heatmap per movable class. A caption then names
    # the centres scoring object_threshold or more and counts every centre by its score (dataengine.describe_detections)
    # instead of the occupancy's connected groups (None: the groups); `drivepi eval`'s object figures are of the
    # centres it names (None: 0.3).
    use_object_head: bool = False
    object_threshold: float | None = None
    # A caption's count of a class, with these: every heatmap peak counted as its chance of being an agent the LiDAR
    # sees, by its score's bin (heads.calibrated_counts; `drivepi calibrate` measures them on world scenes of a seed
    # neither training nor eval uses). None: the 64 strongest centres' scores summed (dataengine.expected_counts).
    object_count_bins: list[float] | None = None
    object_count_chances: list[list[float]] | None = None
    # The object head also gives each agent's velocity (vx, vy; CenterPoint's), which captions and filled voxels then
    # use (else the median flow of the agent voxels drawn in its box: heads.agent_velocities).
    object_velocity: bool = False
    # The object head also reads the newest sweep's returns per voxel and the motion image at full resolution through
    # a LiDAR branch of its own with this many channels (heads.ObjectLidar; needs motion_time_bins and
    # use_voxel_returns). 0: none.
    object_lidar_channels: int = 0
    # With an object head: the free voxels inside an agent box scoring this or more take its class (an agent's
    # far side, which no ray reaches; heads.complete_agents). None: the occupancy head's voxels as they are.
    agent_fill_threshold: float | None = None
    # The free voxels up to this many voxels behind a voxel the occupancy head draws of an agent or a traffic cone,
    # along the LiDAR's ray at its height, take that voxel's class and flow, except where the newest sweep saw
    # through (a solid's far side, where the object head has no box; heads.fill_behind). 0: none.
    fill_behind_depth: int = 0
    # What the occupancy head (and the completions above) draw where the newest sweep saw clear through, away from
    # every return and above the road (encoder.SEEN_CLEAR), is free (heads.carve_seen).
    carve_seen_through: bool = False
    # Pedestrians move as their returns do across the sweeps, where the returns show a walk: the object head's
    # boxes (heads.agent_tracks) and every voxel drawn as a pedestrian (heads.walk_flow). Needs motion_time_bins
    # (the motion image) and an object head.
    track_agents: bool = False
    action_hidden: int = 256
    diffusion_train_steps: int = 1000
    diffusion_truncate_step: int = 50
    diffusion_inference_steps: int = 2
    # Special tokens, set when the tokenizer is attached.
    vision_token_id: int | None = None
    trained: bool = False
    tie_word_embeddings: bool = True

    def __post_init__(self, **kwargs: Any) -> None:
        super().__post_init__(**kwargs)
        if self.image_size is None:
            self.image_size = [96, 176]
        if self.occupancy_grid is None:
            self.occupancy_grid = list(GRID_SHAPE)
        self.tie_word_embeddings = bool(self.text_config.tie_word_embeddings)
        if self.bev_size % self.patch_size:
            raise ValueError(f"bev_size {self.bev_size} must be a multiple of patch_size {self.patch_size}")
        if self.use_feature_grounding and not self.use_position_grounding:
            raise ValueError("use_feature_grounding adds to the position grounding: turn use_position_grounding on")
        if self.occupancy_grid[0] % self.bev_size:
            raise ValueError(f"occupancy grid {self.occupancy_grid} must be a multiple of bev_size {self.bev_size}")
        if self.track_agents and not (self.motion_time_bins and self.use_object_head):
            raise ValueError("track_agents tracks the object head's boxes in the motion image: turn use_object_head on "
                             "and give motion_time_bins, or turn track_agents off")
        if self.object_lidar_channels and not (self.use_object_head and self.motion_time_bins and self.use_voxel_returns):
            raise ValueError("object_lidar_channels is the object head's LiDAR branch over the voxel returns and the "
                             "motion image: turn use_object_head and use_voxel_returns on and give motion_time_bins, "
                             "or set it to 0")
        if (self.object_count_bins is None) != (self.object_count_chances is None):
            raise ValueError("object_count_bins and object_count_chances go together: give both or neither")
        if self.object_count_chances is not None:
            bins, chances = self.object_count_bins, self.object_count_chances
            if len(bins) < 2 or any(upper <= lower for lower, upper in zip(bins, bins[1:])):
                raise ValueError(f"object_count_bins {bins}: want two or more rising score edges")
            if len(chances) != len(MOVABLE_CLASSES) or any(len(row) != len(bins) - 1 for row in chances):
                raise ValueError(f"object_count_chances: want {len(MOVABLE_CLASSES)} rows of {len(bins) - 1} chances "
                                 f"(one per class and score bin)")

    @property
    def box_velocity_threshold(self) -> float | None:
        """The weakest score of the object head's boxes that get a velocity: those that fill voxels or are named
        (``DrivePI.agents``); None when neither does."""
        return min((t for t in (self.agent_fill_threshold, self.object_threshold) if t is not None), default=None)

    @property
    def num_vision_tokens(self) -> int:
        return (self.bev_size // self.patch_size) ** 2

    @property
    def num_scene_tokens(self) -> int:
        """Placeholder tokens in the prefix: the vision tokens, then the ego token if there is one."""
        return self.num_vision_tokens + int(self.use_ego_token)

    @property
    def upsample_factor(self) -> int:
        """Occupancy cells per BEV cell along x and y."""
        return self.occupancy_grid[0] // self.bev_size

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> DrivePIConfig:
        if name not in _LLM_PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {list(PRESETS)}")
        llm = dict(_LLM_PRESETS[name])
        llm.update(overrides.pop("text_config", {}))
        vision = dict(_VISION_PRESETS[name])
        vision.update(overrides)
        return cls(text_config=qwen2_config(**llm), preset=name, **vision)


# So that Auto* classes (AutoTokenizer reads config.json too) recognise a DrivePI checkpoint directory.
AutoConfig.register(DrivePIConfig.model_type, DrivePIConfig, exist_ok=True)
