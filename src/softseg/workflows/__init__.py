"""The workflows: one library call per command, the layer the two shells (:mod:`softseg.cli`, argument parsing,
and :mod:`softseg.api`, for notebooks) stand on.  One module per command family (:mod:`.fmu`, :mod:`.identify`,
:mod:`.design`, :mod:`.cosim`, :mod:`.sweep` with the envelope, :mod:`.rig` with deploy, :mod:`.report`,
:mod:`.plot`, :mod:`.accel`), and :mod:`.workspace`, the policy they share (the workspace pickup, the true plant,
the box, where outputs go, the "used" lines, the verdict and its exit code).  Each function takes keyword
arguments named after the command's options, says the command's lines through ``say`` (default ``print``) and
returns an :class:`~softseg.workflows.workspace.Outcome` carrying the exit code; bad input raises a
``SoftsegError``.  The submodules import the library where they use it, so ``softseg --help`` stays quick.
"""

__all__ = ["accel", "cosim", "design", "fmu", "identify", "plot", "report", "rig", "sweep", "workspace"]
