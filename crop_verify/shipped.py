"""The property sets shipped inside the package, named by bare names such as ``hardcoded``, and the example files.

The JSON files live in ``crop_verify/data/properties/`` (package data, so a wheel carries them); the checkout's
``properties/`` only links to them. Every default that names a property set uses a bare name, so it resolves from
the installed package whatever the working directory. ``crop_verify/data/examples/`` holds small files in other
formats for first tries (VNN-LIB: two of ``hardcoded``'s properties as ``crop-verify properties export`` writes them).
"""

from __future__ import annotations

from pathlib import Path

from crop_verify.errors import InputError

PROPERTIES_DIR = Path(__file__).parent / "data" / "properties"
EXAMPLES_DIR = Path(__file__).parent / "data" / "examples"


def property_sets() -> tuple[str, ...]:
    """The bare names of the shipped property sets, sorted."""
    return tuple(sorted(p.stem for p in PROPERTIES_DIR.glob("*.json")))


def property_set_path(name: str, error: type[Exception] = InputError) -> Path:
    """The file of the shipped set ``name``; an unknown name raises ``error`` listing the shipped ones."""
    path = PROPERTIES_DIR / f"{name}.json"
    if not is_bare_name(name) or not path.is_file():
        raise error(f"{name!r} is not a shipped property set (shipped: {', '.join(property_sets())})")
    return path


def is_bare_name(ref: str | Path) -> bool:
    """True for a name without folder or suffix (``hardcoded``), the way a shipped set is named."""
    text = str(ref)
    return bool(text) and "/" not in text and "\\" not in text and "." not in text


def resolve_properties(ref: str | Path, error: type[Exception] = InputError) -> Path:
    """The file ``ref`` names: an existing path as it is, else a bare name as the shipped set of that name.

    A bare name that is neither raises ``error``; any other path is returned as it is, for the reader to report.
    """
    path = Path(ref)
    if path.exists() or not is_bare_name(ref):
        return path
    if not (PROPERTIES_DIR / f"{ref}.json").is_file():
        raise error(f"{ref}: no such file, and not a shipped property set (shipped: {', '.join(property_sets())})")
    return PROPERTIES_DIR / f"{ref}.json"


def examples() -> tuple[str, ...]:
    """The file names of the shipped examples, sorted."""
    return tuple(sorted(p.name for p in EXAMPLES_DIR.iterdir() if p.is_file()))


def example_path(name: str, error: type[Exception] = InputError) -> Path:
    """The file of the shipped example ``name`` (e.g. ``P_back.vnnlib``); an unknown name raises ``error`` listing
    them."""
    if name not in examples():
        raise error(f"{name!r} is not a shipped example (shipped: {', '.join(examples())})")
    return EXAMPLES_DIR / name
