"""MCAP in and out: robot recordings → LeRobot v3.0 datasets, datasets → MCAP for Foxglove/Rerun.

    from tacodata.io import ingest, export_mcap, load_mapping
    ds, report = ingest(["run1.mcap"], load_mapping("fr3.yaml"), "datasets/real")
    export_mcap(ds, "real.mcap")
"""

from tacodata.io.mapping import Mapping, load_mapping
from tacodata.io.mapping import from_dict as from_dict_mapping
from tacodata.io.mcap_export import EXPORTERS, export, export_mcap
from tacodata.io.mcap_ingest import ingest

__all__ = ["EXPORTERS", "Mapping", "export", "export_mcap", "from_dict_mapping", "ingest", "load_mapping"]
