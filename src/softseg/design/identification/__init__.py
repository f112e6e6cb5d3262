"""Grey-box identification of k, d and alpha from sum-of-sines trials (draft section 3, Fig 5).

Trials are read from the rig or made with the FMU (:mod:`.trials`), fitted one by one on the reduced model
with the geometry known (:mod:`.fit`), and written to ``params.toml`` (:mod:`.params`; read back by
:func:`softseg.realtime.params.load_params`, on the workstation and the Pi alike).  The model, the estimator,
what data is refused and the box are in docs/design.md, "Identification".

Examples
--------
>>> from softseg.design.identification.excitation import make_plan
>>> from softseg.design.identification import identify, synthetic_trials
>>> plan = make_plan("draft")                                          # doctest: +SKIP
>>> trials = synthetic_trials(plan, truth={"k": 0.6}, noise_deg=0.03)  # doctest: +SKIP
>>> result = identify(trials)                                          # doctest: +SKIP
>>> result.nominal["k"], result.bounds["delta_k"]                      # doctest: +SKIP
>>> result.plot().savefig("fig5.png")                                  # doctest: +SKIP
"""

from softseg.design.identification.fit import (
    CONFIDENCE_METHOD,
    DEFAULT_SEARCH_BOX,
    MAX_NRMSE,
    PLANT_BOX_METHOD,
    IdentificationResult,
    PoorFitError,
    fit_problems,
    identify,
)
from softseg.design.identification.params import write_params
from softseg.design.identification.reduced_model import simulate_reduced
from softseg.design.identification.trials import (
    MAX_GAP_PERIODS,
    RIG_DROPPED_STATES,
    Trial,
    check_trial,
    load_trials,
    read_rig_trial,
    synthetic_trials,
    write_trials,
)
from softseg.realtime.params import ESTIMATED, UNITS, load_params

__all__ = [
    "ESTIMATED",
    "UNITS",
    "DEFAULT_SEARCH_BOX",
    "Trial",
    "IdentificationResult",
    "load_trials",
    "read_rig_trial",
    "RIG_DROPPED_STATES",
    "MAX_GAP_PERIODS",
    "write_trials",
    "synthetic_trials",
    "simulate_reduced",
    "identify",
    "check_trial",
    "fit_problems",
    "PoorFitError",
    "MAX_NRMSE",
    "PLANT_BOX_METHOD",
    "CONFIDENCE_METHOD",
    "write_params",
    "load_params",
]
