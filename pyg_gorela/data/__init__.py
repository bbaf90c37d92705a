"""Map and track containers and the HeteroData builders of pyg-gorela."""

from pyg_gorela.data.map import LANE_TYPES, MARK_TYPES, Crosswalk, Lane, MapElements
from pyg_gorela.data.tracks import (
    DEFAULT_BOX_SIZE,
    MIN_HEADING_SPEED,
    OBJECT_TYPES,
    AgentTracks,
    default_box_size,
    history_velocity_from_positions,
    history_yaw_from_velocity,
    object_type_index,
)
from pyg_gorela.data.lane_graph import LANE_FEATURE_DIM, LANE_FEATURE_NAMES, LANE_RELATIONS, build_lane_graph
from pyg_gorela.data.scene_graph import (
    agent_history_features,
    build_scene_graph,
    global_goal_node,
    history_feature_columns,
    history_feature_dim,
    history_pair_pose_settings,
)

__all__ = [
    "Lane",
    "Crosswalk",
    "MapElements",
    "LANE_TYPES",
    "MARK_TYPES",
    "AgentTracks",
    "OBJECT_TYPES",
    "DEFAULT_BOX_SIZE",
    "default_box_size",
    "object_type_index",
    "history_velocity_from_positions",
    "history_yaw_from_velocity",
    "MIN_HEADING_SPEED",
    "build_lane_graph",
    "LANE_RELATIONS",
    "LANE_FEATURE_NAMES",
    "LANE_FEATURE_DIM",
    "build_scene_graph",
    "agent_history_features",
    "history_feature_dim",
    "history_feature_columns",
    "history_pair_pose_settings",
    "global_goal_node",
]
