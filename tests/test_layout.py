"""The import graph's directions (docs/ARCHITECTURE.md), over every import of the project's modules, those
inside functions included: the libraries never import mrslam or each other, io/ and net/ never import the
layers above them, only mrslam/net/transport.py imports zenoh."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ABOVE_IO_NET = ("mrslam.eval", "mrslam.vo", "mrslam.fleet", "mrslam.replay", "mrslam.assembly", "mrslam.query",
                "mrslam.cli")


def _imports(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, module) of every import statement in the file, relative ones resolved."""
    pkg = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    out = []
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Import):
            out += [(n.lineno, a.name) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            base = n.module or ""
            if n.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - n.level + 1] + ([base] if base else []))
            out.append((n.lineno, base))
    return out


def _arrows(tops: tuple[str, ...], to: tuple[str, ...], root: Path = ROOT) -> list[str]:
    bad = []
    for top in tops:
        for p in sorted((root / top).rglob("*.py")):
            bad += [f"{p.relative_to(root)}:{line} imports {m}" for line, m in _imports(p, root)
                    if any(m == u or m.startswith(u + ".") for u in to)]
    return bad


def test_io_and_net_import_nothing_above_them():
    assert _arrows(("mrslam/io", "mrslam/net"), ABOVE_IO_NET) == []


def test_the_libraries_import_neither_mrslam_nor_each_other():
    assert _arrows(("place_recognition",), ("mrslam", "backend")) == []
    assert _arrows(("backend",), ("mrslam", "place_recognition")) == []


def test_only_the_transport_imports_zenoh():
    users = {b.split(":")[0] for b in _arrows(("mrslam", "place_recognition", "backend"), ("zenoh",))}
    assert users == {"mrslam/net/transport.py"}


def test_the_checker_sees_a_lazy_import(tmp_path):
    io = tmp_path / "mrslam" / "io"
    io.mkdir(parents=True)
    (io / "probe.py").write_text("import numpy\n\n\ndef f():\n    from mrslam.vo.keyframe import MapStore\n"
                                 "    from ..fleet import x\n    from . import common\n")
    assert _arrows(("mrslam/io",), ABOVE_IO_NET, tmp_path) == ["mrslam/io/probe.py:5 imports mrslam.vo.keyframe",
                                                               "mrslam/io/probe.py:6 imports mrslam.fleet"]
