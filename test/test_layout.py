"""The package's shape: layers that only import downwards, no import cycle, short files.
Read from the syntax trees by scripts/layout_report.py (nothing is imported)."""
import importlib.util
import sys
from pathlib import Path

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


def test_no_file_over_500_lines():
    big = {str(p.relative_to(REPO)): n for p in (REPO / "tie_ros").rglob("*.py")
           if (n := len(p.read_text().splitlines())) > 500}
    assert big == {}
