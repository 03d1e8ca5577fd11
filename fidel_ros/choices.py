"""Names of the choices that the core, the CLI and the node all offer, in one place.

This module imports nothing, so the CLI can build its parser without loading torch.
"""

# Temporal alignment of a query frame to the memory steps (fidel_ros.scoring).
SEARCHES = ('filter', 'tracked', 'full')
DEFAULT_SEARCH = 'filter'
# How the demonstrations are aligned onto the memory steps (fidel_ros.build).
ALIGNMENTS = ('dtw', 'progress')
DEFAULT_ALIGNMENT = 'dtw'
