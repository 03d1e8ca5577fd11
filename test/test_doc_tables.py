"""The hand-kept tables of the pages against the code they describe: the README's stop
bridge parameters (fidel_ros.ros.parameters.STOP_BRIDGE_PARAMETERS), the launch file's
arguments in docs/ros-interface.md (launch/fidel.launch.py, read as text: launch_ros need
not be installed) and the /diagnostics keys (the README's for the monitor,
docs/ros-interface.md's for each camera, docs/deployment.md's for the stop bridge) and the
fields of ~/score (msg_defs/msg/AnomalyScore.msg, CameraScore.msg) in docs/ros-interface.md.
The monitor's parameter table is generated and checked by test/ros/test_parameters.py."""

from __future__ import annotations

import ast
import pathlib
import re
from types import SimpleNamespace

from fidel_ros.core import choices
from fidel_ros.ros.monitor_diagnostics import camera_values, Counters, diagnostic_values
from fidel_ros.ros.parameters import STOP_BRIDGE_PARAMETERS
from fidel_ros.runtime.frames import FrameAccounting

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _section(page: str, heading: str) -> str:
    """The text of ``page`` under ``heading`` up to the next heading of any level."""
    text = (ROOT / page).read_text()
    start = text.index(f'\n{heading}\n') + len(heading) + 2
    following = re.search(r'\n#{1,6} ', text[start:])
    return text[start:start + following.start()] if following else text[start:]


def _rows(section: str) -> list[list[str]]:
    """The cells of each row of the first table in ``section`` (the header row left out)."""
    rows = [line for line in section.splitlines() if line.startswith('|')]
    return [[cell.strip() for cell in row.strip('|').split(' | ')] for row in rows[2:]]


def _ticked(cell: str) -> list[str]:
    return re.findall(r'`([^`]*)`', cell)


def _yaml(value: object) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return str(value)


def test_readme_stop_bridge_table_is_the_bridges_parameters():
    documented: dict[str, str] = {}
    for name_cell, default_cell, *_ in _rows(_section('README.md', '### Stop bridge')):
        names, values = _ticked(name_cell), _ticked(default_cell)
        assert len(names) == len(values), f'README stop bridge row {name_cell}: one default ' \
            'per name'
        documented.update(zip(names, values))
    declared = {p.name: _yaml(p.default) for p in STOP_BRIDGE_PARAMETERS}
    assert sorted(documented) == sorted(declared), 'the README stop bridge table and ' \
        'STOP_BRIDGE_PARAMETERS name different parameters'
    for name, default in declared.items():
        assert documented[name] == default, \
            f'README: stop bridge {name} defaults to {documented[name]}, the code to {default}'


def _launch_arguments() -> dict[str, str | None]:
    """Each DeclareLaunchArgument of the launch file: name -> default as the page writes it
    (None: no default, the argument is required)."""
    tree = ast.parse((ROOT / 'launch' / 'fidel.launch.py').read_text())
    found: dict[str, str | None] = {}
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and getattr(node.func, 'id', '') ==
                'DeclareLaunchArgument'):
            continue
        name = ast.literal_eval(node.args[0])
        default = next((k.value for k in node.keywords if k.arg == 'default_value'), None)
        if default is None:
            found[name] = None
        elif isinstance(default, ast.Constant):
            found[name] = "''" if default.value == '' else default.value
        elif isinstance(default, ast.Name):  # a constant of fidel_ros.core.choices
            found[name] = getattr(choices, default.id)
        else:  # os.path.join(config, 'NAME.yaml'): the package's config folder
            assert isinstance(default, ast.Call), ast.dump(default)
            found[name] = 'config/' + ast.literal_eval(default.args[-1])
    return found


def test_ros_interface_launch_table_is_the_launch_files_arguments():
    documented = {}
    for name_cell, default_cell, *_ in _rows(_section('docs/ros-interface.md',
                                                      '## Launch file')):
        (name,) = _ticked(name_cell)
        ticked = _ticked(default_cell)
        documented[name] = ticked[0] if ticked else None
        if not ticked:
            assert default_cell == '(required)', f'launch argument {name}: {default_cell}'
    declared = _launch_arguments()
    assert sorted(documented) == sorted(declared), 'docs/ros-interface.md and ' \
        'launch/fidel.launch.py name different launch arguments'
    for name, default in declared.items():
        assert documented[name] == default, \
            f'launch argument {name}: the page says {documented[name]}, the file {default}'


def _bridge_keys() -> set[str]:
    """The keys of the stop bridge's /diagnostics values (the dict literal assigned to
    ``values`` in its _publish_diagnostics)."""
    tree = ast.parse((ROOT / 'fidel_ros' / 'ros' / 'stop_bridge.py').read_text())
    method = next(n for n in ast.walk(tree)
                  if isinstance(n, ast.FunctionDef) and n.name == '_publish_diagnostics')
    literal = next(n.value for n in ast.walk(method) if isinstance(n, ast.Assign) and
                   getattr(n.targets[0], 'id', '') == 'values')
    assert isinstance(literal, ast.Dict)
    return {ast.literal_eval(key) for key in literal.keys if key is not None}


def test_every_diagnostics_key_is_documented():
    report = FrameAccounting().report(0)
    values = diagnostic_values(report, Counters(), state='active', input_topic='/image',
                               failure_latched=False, stop_reason='', cannot_score='',
                               episode=0, vlm_backend='none', vlm_stats=None)
    monitor = set(values) | {'cameras'}  # with several cameras (monitor_diagnostics)
    camera_report = SimpleNamespace(frames=report, pairing=SimpleNamespace(
        paired=0, unpaired=0, missing=0, last_reason=''))
    camera = set(camera_values('wrist', '/wrist/image_raw', 1, camera_report))
    bridge = _bridge_keys()
    assert 'monitor_silent' in bridge and 'last_problem' in bridge
    for page, heading, keys in (('README.md', '### Diagnostics', monitor),
                                ('docs/ros-interface.md', '### `/diagnostics`', camera),
                                ('docs/deployment.md', "## The stop bridge's diagnostics",
                                 bridge)):
        text = _section(page, heading)
        missing = sorted(key for key in keys if f'`{key}`' not in text)
        assert not missing, f'{page} ({heading}) does not name the keys {missing}'


def _msg_fields(name: str) -> list[str]:
    """The field names of message NAME of msg_defs (constants and comments left out)."""
    fields = []
    for line in (ROOT / 'msg_defs' / 'msg' / f'{name}.msg').read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if line and '=' not in line:
            fields.append(line.split()[1])
    return fields


def test_ros_interface_names_every_field_of_the_score_message():
    text = _section('docs/ros-interface.md', '### `~/score` (`fidel_msgs/AnomalyScore`)')
    fields = [f for f in _msg_fields('AnomalyScore') if f != 'header']
    missing = sorted(f for f in fields + _msg_fields('CameraScore') if f'`{f}`' not in text)
    assert fields and not missing, f'docs/ros-interface.md (~/score) does not name {missing}'
