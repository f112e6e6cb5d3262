"""Writing ``params.toml``: the identified plant, its box and confidence, the per-trial table and provenance.

The reader, shared with the Pi, is :func:`softseg.realtime.params.load_params`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from softseg.design.identification.fit import CONFIDENCE_METHOD, PLANT_BOX_METHOD, IdentificationResult
from softseg.design.identification.trials import provenance
from softseg.files import toml_table, toml_value, write_atomic
from softseg.realtime.params import ESTIMATED

__all__ = ["write_params"]


def write_params(path: str | os.PathLike, result: IdentificationResult) -> Path:
    """Write ``params.toml``: nominal k, d, alpha, their bounds, the per-trial table and the provenance.

    Keys at the top: ``k`` [N.m/rad], ``d`` [N.m.s/rad], ``alpha`` [N.m/psi]
    and ``delta_k``, ``delta_d``, ``delta_alpha`` (absolute, same units: the
    plant box); tables ``[plant_box]`` (how it was made, the half-widths in %),
    ``[confidence]`` (the estimator confidence ``conf_k``, ``conf_d``,
    ``conf_alpha``: what the noise alone allows, kept apart from the box),
    ``[fit]`` (model, method, coverage), ``[model]`` (the known plant
    parameters the fit assumed), ``[truth]`` (synthetic data: the truth and
    ``noise_deg``) and ``[[trial]]`` (estimates, NRMSE, data SHA-256).  The
    file is written beside ``path`` and renamed into place (an existing file
    is replaced; on error nothing changes).

    Returns
    -------
    Path
    """
    path = Path(path)
    r = result
    nom, b = r.nominal, r.bounds
    cov = r.coverage
    files = ", ".join(r.names)
    prov = provenance(f"identify: {r.n_trials} trials ({files})")
    text = "# softseg identified plant parameters (units: docs/model.md); read with load_params\n"
    text += f"provenance = {toml_value(prov)}\n"
    text += f"k = {toml_value(nom['k'])}  # N.m/rad, mean over the trials\n"
    text += f"d = {toml_value(nom['d'])}  # N.m.s/rad\n"
    text += f"alpha = {toml_value(nom['alpha'])}  # N.m/psi\n"
    text += f"delta_k = {toml_value(b['delta_k'])}  # N.m/rad, the plant box's largest |k - k0| (its hull)\n"
    text += f"delta_d = {toml_value(b['delta_d'])}  # N.m.s/rad\n"
    text += f"delta_alpha = {toml_value(b['delta_alpha'])}  # N.m/psi, absolute (not relative to alpha)\n"
    box_pct, conf = r.relative_pct(b, "delta_"), r.confidence
    text += ("\n[plant_box]  # what a design must hold over: alpha +- delta_alpha, k/alpha and d/alpha in their ranges "
             "(softseg design, sweep and report --box identified)\n")
    shape = {k: b[k] for k in ("shape", "delta_k_per_alpha", "delta_d_per_alpha") if k in b}
    text += toml_table({"method": PLANT_BOX_METHOD, "units": "delta_k N.m/rad, delta_d N.m.s/rad, delta_alpha N.m/psi, "
                        "delta_k_per_alpha psi/rad, delta_d_per_alpha psi.s/rad", **shape,
                        **{f"delta_{n}_pct": box_pct[n] for n in ESTIMATED}})
    text += "\n[confidence]  # what the noise alone allows (not a box to design for)\n"
    conf_pct = r.relative_pct(conf, "conf_")
    text += toml_table({"method": CONFIDENCE_METHOD, "units": "conf_k N.m/rad, conf_d N.m.s/rad, conf_alpha N.m/psi",
                        **conf, **{f"conf_{n}_pct": conf_pct[n] for n in ESTIMATED}})
    fit = {"model": r.model,
           "method": "scipy.optimize.least_squares (trf) per trial in log k, log d, log alpha and theta0; "
                     "exact sensitivity Jacobian",
           "n_trials": r.n_trials, "nrmse_max": float(np.max(r.nrmse)), "nrmse_min": float(np.min(r.nrmse)),
           "elapsed_s": float(r.elapsed_s),
           "coverage": cov.text, "covers_task": bool(cov.covers_task), "task_deg": list(cov.task_deg),
           "theta_min_deg": cov.theta_min_deg, "theta_max_deg": cov.theta_max_deg, "u_min_psi": cov.u_min_psi,
           "u_max_psi": cov.u_max_psi,
           "start": [r.start[n] for n in ESTIMATED]}
    if math.isfinite(cov.theta_static_min_deg):
        fit.update(theta_static_min_deg=cov.theta_static_min_deg, theta_static_max_deg=cov.theta_static_max_deg)
    for n in ESTIMATED:
        fit[f"search_box_{n}"] = list(r.search_box[n])
    fit["notes"] = list(r.notes)
    text += "\n[fit]\n" + toml_table(fit)
    text += "\n[model]  # the known plant parameters the fit assumed\n"
    text += toml_table({k: v for k, v in r.params.as_dict().items() if k not in ESTIMATED})
    if r.truth is not None:
        text += "\n[truth]  # synthetic data: the FMU's overrides of Parameters() and the noise on theta\n"
        text += toml_table({**r.truth, "noise_deg": float(r.noise_deg or 0.0),
                            **({"source": r.truth_source} if r.truth_source else {})})
    for row in r.per_trial:
        text += "\n[[trial]]\n" + toml_table(row)
    return write_atomic(path, text, "parameters")
