"""The package as a whole: the CLI entry point, its commands and the room layout."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_cli_reports_version():
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "--version"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "softrom, version" in out.stdout


def test_pipeline_commands_are_registered():
    from softrom.pipeline.cli import main

    for name in ("run", "status", "show", "verify", "gc"):
        assert name in main.commands, name
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "run", "--help"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    for option in ("--config", "--mesh", "--store", "--jobs", "--backend", "--scheduler",
                   "--json", "--quiet"):
        assert option in out.stdout, option


def test_rooms_are_visible_in_the_layout():
    import softrom.fem
    import softrom.pipeline
    import softrom.runtime
    import softrom.stages

    for folder, module in (("fem", softrom.fem), ("stages", softrom.stages),
                           ("pipeline", softrom.pipeline), ("runtime", softrom.runtime)):
        assert (REPO / folder / "README.md").read_text().strip(), folder
        assert Path(module.__file__).resolve().parent == REPO / folder
    assert (REPO / "artifacts" / "README.md").is_file()


def _imported_after(code: str) -> set[str]:
    """The top-level modules a fresh interpreter has imported after running ``code``."""
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\n"
                          "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"],
                         capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def test_stating_keys_imports_no_solver_or_kernel_library():
    # a no-change `softrom run` / `softrom status` reads configs, declarations and code
    # digests only: importing numba, OSQP or h5py there costs more than the whole check
    loaded = _imported_after(
        "from softrom.pipeline.config import load_config\n"
        "from softrom.pipeline.graph import default_graph\n"
        "c = load_config('tiny'); g = default_graph().for_config(c); g.keys(c)")
    assert {"numba", "osqp", "h5py", "zarr", "matplotlib"} & loaded == set()


def test_lazy_package_exports_resolve_and_match_their_imports():
    import ast
    import importlib

    for package in ("softrom.fem", "softrom.runtime"):
        module = importlib.import_module(package)
        for name in module.__all__:
            assert getattr(module, name) is not None, (package, name)
        # the TYPE_CHECKING imports are what the code digest follows: they must be the
        # lazily imported names exactly
        tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
        typed = {(node.module, a.name) for stmt in tree.body if isinstance(stmt, ast.If)
                 for node in ast.walk(stmt) if isinstance(node, ast.ImportFrom)
                 for a in node.names}
        assert typed == {(m, n) for m, names in module._LAZY.items() for n in names}, package
