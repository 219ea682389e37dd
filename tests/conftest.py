"""What every test file shares: the helper modules of this folder on the import path, imported by
bare name (``builders``: problem, snapshot and trajectory builders; ``gcs_procs``: the ``cduuf
up``/``gcs`` processes; ``sitl_client``: a pymavlink client and the SITL checks). A test module
never imports another test module; what two files need lives in one of those.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from cduuf_mav.scenario import Scenario, load_scenario

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # pytest's default import mode puts it there too; this holds under any mode
    sys.path.insert(0, _HERE)


@pytest.fixture(scope="session")
def paper_sinusoid() -> Scenario:
    """The paper's scenario 2 (``cduuf_mav/scenarios/paper-sinusoid.toml``), loaded once."""
    return load_scenario("paper-sinusoid")
