"""The package's shape: layers that only import downwards, no import cycle, short files,
and every import inside a function saying why it is there.
Read from the syntax trees by scripts/layout_report.py (nothing is imported)."""
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def layout_report():
    spec = importlib.util.spec_from_file_location("layout_report", REPO / "scripts" / "layout_report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module   # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_every_module_sits_in_a_layer():
    report = layout_report()
    loose = [p.name for p in (REPO / "tie_ros").glob("*.py") if p.name != "__init__.py"]
    assert loose == [], f"modules outside the layer folders {report.LAYERS}: {loose}"
    folders = {p.name for p in (REPO / "tie_ros").iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert folders == set(report.LAYERS)


def test_no_import_cycle_and_no_import_up_the_layers():
    report = layout_report()
    modules = report.package_modules(REPO / "tie_ros")
    assert len(modules) > 50
    assert report.cycle_lines(modules) == []
    assert report.upward_lines(modules) == []


def test_the_checks_see_a_cycle_and_an_upward_import(tmp_path):
    report = layout_report()
    package = tmp_path / "tie_ros"
    for layer in ("core", "tools"):
        (package / layer).mkdir(parents=True)
        (package / layer / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "core" / "a.py").write_text("from tie_ros.tools import b\n")
    (package / "tools" / "b.py").write_text("def f():\n    from tie_ros.core import a\n")
    modules = report.package_modules(package)
    assert report.cycle_lines(modules)[0].strip() == "tie_ros.core.a <-> tie_ros.tools.b"
    (upward,) = report.upward_lines(modules)
    assert "tie_ros.core.a:1 (core) imports tie_ros.tools.b (tools)" in upward


def test_every_lazy_import_says_why():
    """An import inside a function needs a comment on its line or within the 3 lines
    above its group of imports (why it is deferred)."""
    report = layout_report()
    modules = report.package_modules(REPO / "tie_ros")
    assert report.unexplained_lines(modules) == []


LAZY_SAMPLE = '''import os  # at the top: not lazy


def explained():
    # torch only here: --help stays fast
    import torch

    import numpy as np
    from scipy import spatial
    from tie_ros.core import b


def on_its_line():
    x = 1
    x += 1
    x += 1
    import yaml  # only for YAML text


# a comment above the def does not count
def silent():
    """# inside a string is no comment"""
    import json


class C:
    def far(self):
        # too far: 4 lines above the import
        x = 1
        x += 1
        x += 1
        import tqdm
'''


def test_the_lazy_import_check(tmp_path):
    report = layout_report()
    package = tmp_path / "tie_ros"
    (package / "core").mkdir(parents=True)
    for init in (package / "__init__.py", package / "core" / "__init__.py", package / "core" / "b.py"):
        init.write_text("")
    (package / "core" / "a.py").write_text(LAZY_SAMPLE)
    modules = report.package_modules(package)
    found = report.lazy_imports("tie_ros.core.a", package / "core" / "a.py")
    assert [(i.function, i.explained) for i in found] == [("explained", True)] * 4 + [
        ("on_its_line", True), ("silent", False), ("C.far", False)]
    assert report.lazy_count_lines(modules) == ["  tie_ros.core.a: 7"]
    assert [line.strip() for line in report.unexplained_lines(modules)] == [
        "tie_ros.core.a:23 in silent: import json", "tie_ros.core.a:32 in C.far: import tqdm"]


def test_no_file_over_500_lines():
    big = {str(p.relative_to(REPO)): n for p in (REPO / "tie_ros").rglob("*.py")
           if (n := len(p.read_text().splitlines())) > 500}
    assert big == {}
