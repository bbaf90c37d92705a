r"""Forecasters, their output contract and the goal samplers."""

from pyg_gorela.models.forecast import Forecast
from pyg_gorela.models.goal_sampler import greedy_goal_sample, topk_goal_sample
from pyg_gorela.models.constant_velocity import ConstantVelocity
from pyg_gorela.models.lane_following import ConstantVelocityAlongLane
from pyg_gorela.models.gorela import GoRela, GoRelaConfig
from pyg_gorela.models.checkpoint import CheckpointError, UnsafeCheckpointError
from pyg_gorela.models.map_cache import MapCache
from pyg_gorela.models.decoder_region import decoder_copy_mask
from pyg_gorela.models.baselines import GATv2Stack, HEATStack
from pyg_gorela.models.hmp_stack import HMPStack
from pyg_gorela.models.shared_inputs import SharedInputs
from pyg_gorela.models.graph_layers import graph_stack, register_graph_layer

__all__ = [
    'Forecast',
    'greedy_goal_sample',
    'topk_goal_sample',
    'ConstantVelocity',
    'ConstantVelocityAlongLane',
    'GoRela',
    'GoRelaConfig',
    'CheckpointError',
    'UnsafeCheckpointError',
    'MapCache',
    'decoder_copy_mask',
    'HMPStack',
    'GATv2Stack',
    'HEATStack',
    'SharedInputs',
    'graph_stack',
    'register_graph_layer',
]
