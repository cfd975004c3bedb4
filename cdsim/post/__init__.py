"""Post-processing of a run folder: reading (runfolder), figures (plots), snapshot analysis (analyze).

Everything here reads only the run folder. The CLI commands ``cdsim plot``, ``cdsim info`` and
``cdsim analyze`` are thin wrappers over ``plots.plot_run``, ``runfolder.run_info`` and
``analyze.analyze_run``. matplotlib is needed for the figures only (imported lazily).
"""

from cdsim.post.runfolder import NotARunError, RunFolder, read_log, run_info

__all__ = ["RunFolder", "NotARunError", "read_log", "run_info"]
