"""Static checks of the Slicer extension packaging (Slicer itself cannot run here)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _listed(cmake: Path) -> set:
    text = cmake.read_text()
    return {Path(tok).name for tok in re.findall(r"[\w./${}-]+\.py\b", text)}


def test_every_library_file_is_listed_in_cmake():
    listed = _listed(ROOT / "MitralGeomLib" / "CMakeLists.txt")
    shipped = {p.name for p in (ROOT / "MitralGeomLib").glob("*.py")}
    assert shipped - listed == set(), f"add to MitralGeomLib/CMakeLists.txt: {sorted(shipped - listed)}"
    assert listed - shipped == set(), f"listed but missing: {sorted(listed - shipped)}"


def test_top_level_cmake_is_an_extension_named_mitralgeom():
    text = (ROOT / "CMakeLists.txt").read_text()
    assert "project(MitralGeom)" in text
    for var in ["EXTENSION_HOMEPAGE", "EXTENSION_CATEGORY", "EXTENSION_CONTRIBUTORS",
                "EXTENSION_DESCRIPTION", "EXTENSION_ICONURL", "EXTENSION_DEPENDS"]:
        assert f"set({var} " in text
    for sub in re.findall(r"add_subdirectory\((\w+)\)", text):
        assert (ROOT / sub / "CMakeLists.txt").is_file()


def test_library_never_imports_qt_or_slicer_at_module_level():
    for py in (ROOT / "MitralGeomLib").glob("*.py"):
        top = [l for l in py.read_text().splitlines() if l.startswith(("import ", "from "))]
        bad = [l for l in top if re.match(r"(import|from) (qt|slicer|ctk|PythonQt)\b", l)]
        assert not bad, f"{py.name} imports {bad} at module level"
