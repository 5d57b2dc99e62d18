"""Rerun inspection of tacodata datasets: blueprint (:mod:`viewer.blueprint`), logging
(:mod:`viewer.log`), what to show and the file (:mod:`viewer.recording`), serving (:mod:`viewer.serve`).

    from viewer import write_recording
    write_recording("tacodata-demo/labelled", "labelled.rrd", episodes=[0, 3])
"""

from viewer.recording import Summary, plan, write_recording

__all__ = ["Summary", "plan", "write_recording"]
