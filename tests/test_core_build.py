"""The compiled C++ core is importable and reports the package version."""
import raycal
from raycal.core import _info


def test_core_version_matches_package():
    assert _info.version() == raycal.__version__
    assert _info.default_threads() >= 1
