"""Names of the choices that the core, the CLI and the node all offer, in one place.

This module imports nothing, so the CLI can build its parser without loading torch.
"""

# Temporal alignment of a query frame to the memory steps (fidel_ros.core.scoring): the
# searches a memory is calibrated with by `fidel build-memory` and that replay and the
# monitor run.
SEARCHES = ('filter',)
DEFAULT_SEARCH = 'filter'
# The searches the filter is compared with, by the study (benchmarks/scenarios.py
# --searches) and `fidel bench`: the scorer implements them, the monitor refuses a memory
# calibrated with one.
COMPARISON_SEARCHES = ('tracked', 'full')
# How the demonstrations are aligned onto the memory steps (fidel_ros.tools.build).
ALIGNMENTS = ('dtw', 'progress')
DEFAULT_ALIGNMENT = 'dtw'
# Threshold rules of fidel_ros.core.thresholds; the monitor and replay apply the configured one.
THRESHOLD_RULES = ('cp_fused', 'cp_space', 'cp_time', 'gaussian', 'global_quantile')
DEFAULT_RULE = 'cp_fused'
# Topics read from recorded bags when none is given (fidel build-memory, replay, sim bags).
DEFAULT_IMAGE_TOPIC = '/camera/image_raw'
DEFAULT_JOINT_TOPIC = '/joint_states'
