"""Every `from mjx_gcrl... import name` (and `from bench...`) in the scripts and the package,
function bodies included, names something that exists: a name moved between modules breaks
a script only when that function runs, often on the device, where a call is costly."""

import ast
import glob
import importlib
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = sorted(glob.glob(os.path.join(ROOT, 'bench', '*.py')) + glob.glob(os.path.join(ROOT, 'mjx_gcrl', '**', '*.py'),
                                                                       recursive=True)
               + [os.path.join(ROOT, f) for f in ('train.py', 'eval.py', 'collect.py')])


def _imports(path):
    """(line, module, name) of each `from <project module> import name` in path."""
    tree = ast.parse(open(path).read(), path)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.split('.')[0] in ('mjx_gcrl', 'bench'):
            for alias in node.names:
                yield node.lineno, node.module, alias.name


@pytest.mark.parametrize('path', FILES, ids=lambda p: os.path.relpath(p, ROOT))
def test_project_imports_name_what_exists(path):
    missing = []
    for line, module, name in _imports(path):
        mod = importlib.import_module(module)
        if name != '*' and not hasattr(mod, name):
            try:
                importlib.import_module(f'{module}.{name}')  # a submodule
            except ModuleNotFoundError:
                missing.append(f'{os.path.relpath(path, ROOT)}:{line}: {module} has no {name}')
    assert not missing, '\n'.join(missing)
