"""The package's folders are layers: each imports only the layers below it (README map)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / 'fidel_ros'
# lowest first; a module may import from its own layer and the ones before it
LAYERS = ['errors', 'core', 'io', 'semantic', 'runtime', 'ros', 'sim', 'tools']


def _layer(module: str) -> str | None:
    parts = module.split('.')
    return parts[1] if len(parts) > 1 and parts[0] == 'fidel_ros' and parts[1] in LAYERS \
        else None


def _imported(path: Path, module: str) -> list[str]:
    """Every module ``path`` imports, anywhere in it, relative imports resolved."""
    package = module.split('.') if path.name == '__init__.py' else module.split('.')[:-1]
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                names.append('.'.join(base + ([node.module] if node.module else [])))
            else:
                names.append(node.module or '')
    return names


def test_each_layer_imports_only_the_layers_below_it():
    upward = []
    modules = 0
    for path in sorted(PACKAGE.rglob('*.py')):
        module = '.'.join(path.relative_to(PACKAGE.parent).with_suffix('').parts)
        module = module.removesuffix('.__init__')
        own = _layer(module)
        if own is None:
            continue
        modules += 1
        for name in _imported(path, module):
            other = _layer(name)
            if other is not None and LAYERS.index(other) > LAYERS.index(own):
                upward.append(f'{module} imports {name}')
    assert modules > 40
    assert not upward, '\n'.join(upward)


def test_the_checker_sees_relative_and_late_imports(tmp_path):
    source = tmp_path / 'worker.py'
    source.write_text('def f():\n    from ..runtime.decision import DecisionPath\n')
    assert _imported(source, 'fidel_ros.semantic.worker') == ['fidel_ros.runtime.decision']
