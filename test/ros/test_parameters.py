"""The settings (fidel_ros.runtime.settings: MonitorSettings' fields) against what is
derived from them and what is written beside them: the node's parameters, config/monitor.yaml,
the README's parameter table, ReplaySettings and `fidel replay`'s options.

config/*.yaml must carry the tables' defaults (same names, values and types: a yaml 5 for a
double parameter fails at start-up); the typed settings must have one field per row with its
default; every replay option must set a field, checked as the node checks its parameter.
"""

from __future__ import annotations

import argparse
from dataclasses import fields, MISSING
from typing import Any, Iterator

import pytest
import yaml

from fidel_ros.runtime.settings import (MonitorSettings, parameter_name, Range, read_settings,
                                        Setting, SETTING, SETTINGS, SettingError)
from fidel_ros.runtime.settings_table import (main as settings_main, markdown_table,
                                              README_BEGIN, README_END, with_table)
from fidel_ros.ros.monitor_settings import check_settings, MonitorSetupError
from fidel_ros.ros.parameters import (defaults, MONITOR_PARAMETERS, monitor_parameter,
                                      STOP_BRIDGE_PARAMETERS)
from fidel_ros.runtime.factory import semantic_filter
from fidel_ros.tools.cli import build_parser, replay_settings
from fidel_ros.tools.replay_settings import replay_fields, ReplaySettings
from ros_helpers import REPO

REPLAY = ['replay', 'episode', '--memory', 'm', '-o', 'out']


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


def test_monitor_settings_declares_one_row_per_field_with_its_default():
    """The table is MonitorSettings' fields: each field is a row, in its order, with the
    field's type and default (a required row has no default) under the parameter's name."""
    got = [(f.name, f.type, f.default) for f in fields(MonitorSettings)]
    want = [(s.field, s.kind.__name__, MISSING if s.required else s.default) for s in SETTINGS]
    assert got == want
    memory = [s for s in SETTINGS if s.required]
    assert [s.name for s in memory] == ['memory']
    assert [SETTING[n].field for n in ('vlm.url', 'heatmap.every_n', 'joint_slop_s')] == \
        ['vlm_url', 'heatmap_every_n', 'joint_slop_s']
    assert parameter_name('vlm_api_key_env') == 'vlm.api_key_env'


def test_readme_carries_the_generated_parameter_table():
    readme = (REPO / 'README.md').read_text()
    assert readme.count(README_BEGIN) == 1 and readme.count(README_END) == 1
    assert with_table(readme) == readme, \
        'README.md: the parameter table is not the settings\' one; run ' \
        '`python -m fidel_ros.runtime.settings_table --readme README.md`'
    table = markdown_table()
    assert all(f'| `{s.name}` |' in table for s in SETTINGS)
    # a row that drifts (here: a default) is found
    drifted = readme.replace('| `joint_slop_s` | `0.05` |', '| `joint_slop_s` | `0.1` |')
    assert drifted != readme and with_table(drifted) != drifted


def test_settings_module_writes_the_table(tmp_path):
    readme = tmp_path / 'README.md'
    readme.write_text(f'# x\n\n{README_BEGIN}\nold\n{README_END}\n\nafter\n')
    assert settings_main(['--readme', str(readme)]) == 0
    table = markdown_table()
    assert readme.read_text() == f'# x\n\n{README_BEGIN}\n{table}{README_END}\n\nafter\n'
    readme.write_text('no markers\n')
    assert settings_main(['--readme', str(readme)]) == 2


def test_tables_are_typed_unique_and_ranged():
    for table in (MONITOR_PARAMETERS, STOP_BRIDGE_PARAMETERS):
        names = [p.name for p in table]
        assert len(names) == len(set(names))
        for parameter in table:
            assert parameter.description.endswith('.'), parameter.name
            assert parameter.descriptor().read_only is not parameter.runtime
    for setting in SETTINGS:
        assert setting.kind in (bool, int, float, str), setting.name
        assert not (setting.range and setting.choices), setting.name
        assert setting.check(setting.default) == setting.default, setting.name
    options = [s.option for s in SETTINGS if s.option]
    assert len(options) == len(set(options))


def test_node_parameters_state_the_tables_ranges():
    # closed ranges as ROS ranges (ROS refuses values outside), the others as text that the
    # node checks at start-up and on each change
    by_name = {p.name: p for p in MONITOR_PARAMETERS}
    assert by_name['qos_depth'].int_range == (1, 100)
    assert by_name['joint_slop_s'].float_range == (0.0, 10.0)
    assert by_name['patch_fraction'].constraints == 'in [0, 1) or -1 (the calibrated fraction)'
    assert by_name['vlm.timeout'].constraints == 'in (0, inf)'
    assert by_name['threshold_rule'].constraints.startswith('one of cp_fused, cp_space')
    assert by_name['search'].constraints.startswith("one of filter or ''")
    descriptor = by_name['heatmap.every_n'].descriptor()
    assert (descriptor.integer_range[0].from_value, descriptor.integer_range[0].to_value) == \
        (1, 1000)
    # the table's rows in its order: nothing else declared
    assert [p.name for p in MONITOR_PARAMETERS] == [s.name for s in SETTINGS]
    assert monitor_parameter(Setting('x', 1.5, 'X.', range=Range(0.0, None))).constraints == \
        'in [0, inf)'


def test_replay_offers_the_table_rows_with_an_option_at_the_nodes_defaults():
    args = build_parser().parse_args(REPLAY)
    settings = replay_settings(args)
    assert isinstance(settings, ReplaySettings) and isinstance(settings, MonitorSettings)
    for setting in SETTINGS:
        value = getattr(settings, setting.field)
        if setting.required:
            assert value == 'm'
        else:
            assert (type(value), value) == (type(setting.default), setting.default), \
                f'{setting.option or setting.name} defaults to {value!r}, the node ' \
                f'parameter {setting.name} to {setting.default!r}'
    # every field that `fidel replay` sets is an option's dest, and nothing else is set
    own = {f.name for f in fields(ReplaySettings)} - {f.name for f in fields(MonitorSettings)}
    dests = {action.dest for action in _replay_parser()._actions} - {'help'}
    assert set(replay_fields()) <= dests
    assert own <= set(replay_fields())
    # the node's own settings are not replay options
    assert not {s.field for s in SETTINGS if not s.option} & dests


def _replay_parser() -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices['replay']


def test_replay_options_set_the_settings_the_node_reads():
    args = build_parser().parse_args(REPLAY + [
        '--search', 'filter', '--compare-rules', '--patch-fraction', '0.25', '--debounce', '3',
        '--task', 'wipe', '--joint-slop-s', '0.2', '--vlm', 'fixed', '--vlm-cooldown', '0',
        '--vlm-max-tokens', '9', '--vlm-fixed-verdict', 'benign', '--encoder-weights', 'w',
        '--video'])
    offline = replay_settings(args)
    parameters = {'memory': 'm', 'search': 'filter', 'compare_rules': True,
                  'patch_fraction': 0.25, 'debounce': 3, 'task_description': 'wipe',
                  'joint_slop_s': 0.2, 'vlm.backend': 'fixed', 'vlm.cooldown': 0.0,
                  'vlm.max_new_tokens': 9, 'vlm.fixed_verdict': 'benign',
                  'encoder_weights': 'w'}
    # as the node reads its parameters: every one, the unset ones at their defaults
    live = read_settings(lambda name: parameters.get(name, SETTING[name].default))
    assert MonitorSettings(**{f.name: getattr(offline, f.name)
                              for f in fields(MonitorSettings)}) == live
    assert (offline.video, offline.output, offline.image_topic) == (True, 'out', ())
    # the same settings object makes the same semantic filter live and offline
    for settings in (offline, live):
        semantic = semantic_filter(settings)
        assert (semantic.name, semantic.backend.verdict) == ('fixed', 'benign')
    # -1 is the calibrated fraction, offline as live
    calibrated = replay_settings(build_parser().parse_args(REPLAY + ['--patch-fraction', '-1']))
    assert calibrated.patch_fraction == -1.0


def test_cli_flags_and_node_parameters_build_the_same_openai_filter():
    args = build_parser().parse_args(REPLAY + [
        '--vlm', 'openai', '--vlm-url', 'http://gpu:9000', '--vlm-model', 'qwen',
        '--vlm-timeout', '3', '--vlm-on-error', 'benign', '--task', 'wipe the table'])
    assert replay_settings(args).task_description == 'wipe the table'
    parameters = {'memory': 'm', 'vlm.backend': 'openai', 'vlm.url': 'http://gpu:9000',
                  'vlm.model': 'qwen', 'vlm.timeout': 3.0, 'vlm.on_error': 'benign'}
    live = read_settings(lambda name: parameters.get(name, SETTING[name].default))
    for settings in (replay_settings(args), live):
        f = semantic_filter(settings)
        assert (f.name, f.timeout, f.on_error) == ('openai', 3.0, 'benign')
        assert (f.backend.endpoint, f.backend.model) == \
            ('http://gpu:9000/v1/chat/completions', 'qwen')
    default = semantic_filter(replay_settings(build_parser().parse_args(REPLAY)))
    assert (default.name, default.on_error) == ('none', 'failure')


@pytest.mark.parametrize('name, value, message', [
    ('threshold_rule', 'median', 'threshold_rule must be one of cp_fused, cp_space'),
    ('patch_fraction', 1.0, 'patch_fraction must be in [0, 1), got 1.0; use -1 for the '
                            'calibrated fraction'),
    ('search', 'full', "search must be one of filter or ''"),
    ('image_transport', 'theora', 'image_transport must be one of raw, compressed'),
    ('vlm.response_format', 'xml', 'vlm.response_format must be one of auto'),
    ('joint_slop_s', 11.0, 'joint_slop_s must be in [0, 10], got 11.0'),
    ('torch_threads', 0, 'torch_threads must be in [1, inf), got 0'),
])
def test_the_node_refuses_what_the_table_refuses(name, value, message):
    parameters = {'memory': 'm', name: value}
    settings = read_settings(lambda key: parameters.get(key, SETTING[key].default))
    with pytest.raises(MonitorSetupError) as refused:
        check_settings(settings)
    assert str(refused.value).startswith(message)
    with pytest.raises(SettingError) as also:
        SETTING[name].check(value)
    assert str(also.value) == str(refused.value)
