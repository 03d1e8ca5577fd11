"""The nodes' parameter tables (fidel_ros.ros.parameters) against the params files and the CLI.

One table per node declares its parameters; config/*.yaml must carry the table's defaults
(same names, values and types: a yaml 5 for a double parameter fails at start-up), and the
`fidel replay` options that stand for a node parameter must default to the same value.
"""

from __future__ import annotations

from typing import Any, Iterator

import pytest
import yaml

from fidel_ros.core.settings import RANGES
from fidel_ros.ros.parameters import defaults, MONITOR_PARAMETERS, STOP_BRIDGE_PARAMETERS
from fidel_ros.semantic import VLM_PARAMETERS
from fidel_ros.tools.cli import build_parser
from ros_helpers import REPO

# node parameter -> the `fidel replay` option's dest, for every setting both have
REPLAY_OPTIONS = {
    'device': 'device', 'threshold_rule': 'threshold_rule', 'compare_rules': 'compare_rules',
    'search': 'search',
    'debounce': 'debounce', 'patch_fraction': 'patch_fraction',
    'encoder_weights': 'encoder_weights', 'task_description': 'task',
    'vlm.backend': 'vlm', 'vlm.url': 'vlm_url', 'vlm.model': 'vlm_model',
    'vlm.timeout': 'vlm_timeout', 'vlm.on_error': 'vlm_on_error',
    'vlm.max_new_tokens': 'vlm_max_tokens', 'vlm.device': 'vlm_device',
    'vlm.min_consecutive': 'vlm_min_consecutive', 'vlm.cooldown': 'vlm_cooldown',
    'vlm.response_format': 'vlm_response_format', 'vlm.clip_frames': 'vlm_clip_frames',
    'vlm.fixed_verdict': 'vlm_fixed_verdict', 'vlm.fixed_delay': 'vlm_fixed_delay',
}
# The node says "unset" with '' (the memory's search, the packaged weights, ...) or -1 (the
# calibrated patch fraction), the CLI with None.
NODE_UNSET = {'search': '', 'encoder_weights': '', 'task_description': '', 'vlm.url': '',
              'vlm.model': '', 'patch_fraction': -1.0}
# vlm.api_key_env has no option (the CLI reads the default variable); torch_threads differs by
# design: the node takes 1 (it shares a small robot computer with DDS, the camera driver and
# the policy), the CLI fidel_ros.core.settings.default_threads() for the machine it runs on.
NOT_IN_REPLAY = {'vlm.api_key_env', 'torch_threads'}


def _flatten(tree: dict[str, Any], prefix: str = '') -> Iterator[tuple[str, Any]]:
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _flatten(value, f'{prefix}{key}.')
        else:
            yield f'{prefix}{key}', value


@pytest.mark.parametrize('name, table', [('monitor.yaml', MONITOR_PARAMETERS),
                                         ('stop_bridge.yaml', STOP_BRIDGE_PARAMETERS)])
def test_params_file_carries_the_tables_defaults(name, table):
    document = yaml.safe_load((REPO / 'config' / name).read_text())
    assert list(document) == ['/**']
    in_file = dict(_flatten(document['/**']['ros__parameters']))
    expected = defaults(table)
    assert sorted(in_file) == sorted(expected), f'config/{name} and the table name different ' \
        'parameters'
    for key, value in in_file.items():
        assert (type(value), value) == (type(expected[key]), expected[key]), \
            f'config/{name}: {key} is {value!r}, the table says {expected[key]!r}'


def test_tables_are_typed_unique_and_ranged():
    for table in (MONITOR_PARAMETERS, STOP_BRIDGE_PARAMETERS):
        names = [p.name for p in table]
        assert len(names) == len(set(names))
        for parameter in table:
            assert parameter.description.endswith('.'), parameter.name
            assert parameter.descriptor().read_only is not parameter.runtime
    monitor = {p.name: p for p in MONITOR_PARAMETERS}
    for name, spec in RANGES.items():  # every shared range is stated on the node's parameter
        assert monitor[name].constraints.startswith(f'in {spec.text()}'), name
    assert {f'vlm.{name}' for name, _, _ in VLM_PARAMETERS} <= set(monitor)


def test_replay_options_default_to_the_monitors_parameters():
    args = build_parser().parse_args(['replay', 'episode', '--memory', 'm', '-o', 'out'])
    table = defaults(MONITOR_PARAMETERS)
    assert set(REPLAY_OPTIONS) | NOT_IN_REPLAY >= {n for n in table if n.startswith('vlm.')}
    for name, dest in REPLAY_OPTIONS.items():
        cli = getattr(args, dest)
        node = table[name]
        if name in NODE_UNSET:
            assert (node, cli) == (NODE_UNSET[name], None), name
        else:
            assert (type(cli), cli) == (type(node), node), \
                f'fidel replay --{dest.replace("_", "-")} defaults to {cli!r}, the node ' \
                f'parameter {name} to {node!r}'


def test_build_memory_and_the_node_default_to_the_same_device():
    args = build_parser().parse_args(['build-memory', 'demos', '-o', 'memory'])
    assert args.device == defaults(MONITOR_PARAMETERS)['device'] == 'auto'
