"""The report's pages as matplotlib Figures (no pyplot state: every figure is a ``Figure``).

Each function takes what :mod:`softseg.reports.report` computed and returns one
landscape A4 figure.  One colour per controller everywhere (:data:`softseg.design.style.CONTROLLER_COLOURS`).
Every page is drawn with mathtext off (:func:`softseg.design.plotting.no_mathtext`):
the paths, file and scenario names on them are printed as written.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from softseg.design.plotting import no_mathtext
from softseg.design.style import (
    CONTROLLER_COLOURS,
    CONTROLLER_LABELS,
    MODE_ALPHA,
    MODE_COLOURS,
    PRESSURE_LABEL,
    PRESSURE_STYLES,
    THETA_LABEL,
    TIME_LABEL,
    TORQUE_LABEL,
    shade_modes,
)
from softseg.plant_fmu import segment_numpy

__all__ = ["PAGE_SIZE", "title_page", "model_page", "identification_page",
           "margins_page", "tracking_page", "table2_page", "chatter_page", "robustness_page"]

#: Landscape A4 [inch].
PAGE_SIZE = (11.69, 8.27)
#: One colour per Table 2 row label.


def _page(title: str | None = None) -> Figure:
    fig = Figure(figsize=PAGE_SIZE, layout="constrained")
    if title:
        fig.suptitle(title, fontsize=14, fontweight="bold")
    return fig


def _fmt(x, spec: str = ".3f") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return format(x, spec)


# --------------------------------------------------------------------------- 1 title
@no_mathtext
def title_page(lines: list[tuple[str, str]], heading: str, subtitle: str) -> Figure:
    """``lines``: (key, value) pairs of the provenance, printed as a two-column list."""
    fig = Figure(figsize=PAGE_SIZE)
    fig.text(0.5, 0.93, heading, ha="center", va="top", fontsize=20, fontweight="bold")
    fig.text(0.5, 0.875, subtitle, ha="center", va="top", fontsize=12)
    y = 0.80
    step = min(0.034, 0.74 / max(1, len(lines)))
    size = 9 if step >= 0.028 else 7.5
    for key, value in lines:
        fig.text(0.06, y, key, ha="left", va="top", fontsize=size, fontweight="bold")
        fig.text(0.30, y, value, ha="left", va="top", fontsize=size, family="monospace")
        y -= step
    return fig


# --------------------------------------------------------------------------- 2 model
def _in_plane(xyz, psi: float):
    """(horizontal displacement in the bending plane, z): -(x cos psi + y sin psi) and z (docs/model.md)."""
    x, y, z = xyz
    return -(x * np.cos(psi) + y * np.sin(psi)), z


@no_mathtext
def model_page(params, data_fit=None) -> Figure:
    """Tip position over the bending range with and without the offset r; with rig data, predicted vs measured.

    ``data_fit``: None or a list of (name, t_s, measured (x, z)/L, predicted (x, z)/L).
    """

    fig = _page("2  Model: tip position over the bending range (eq 1, offset r)")
    ncols = 3 if data_fit else 2
    axes = fig.subplots(1, ncols)
    theta_deg = np.linspace(-90.0, 90.0, 361)
    th = np.radians(theta_deg)
    P0 = params.replace(l_rect=0.0)
    x_r, z_r = _in_plane(segment_numpy.tip_position(th, params), params.psi)
    x_0, z_0 = _in_plane(segment_numpy.tip_position(th, P0), params.psi)
    a = axes[0]
    a.plot(1e3 * x_r, 1e3 * z_r, color="k", label=f"with offset r (l_rect = {1e3 * params.l_rect:g} mm)")
    a.plot(1e3 * x_0, 1e3 * z_0, color="0.5", ls="--", label="without offset (l_rect = 0)")
    for deg in (-90, -45, 0, 45, 90):
        i = int(np.argmin(np.abs(theta_deg - deg)))
        a.plot(1e3 * x_r[i], 1e3 * z_r[i], "o", color="k", ms=3)
        a.annotate(f"{deg:g}°", (1e3 * x_r[i], 1e3 * z_r[i]), textcoords="offset points", xytext=(4, 4),
                   fontsize=8)
    a.set_xlabel("tip, horizontal in the bending plane [mm]")
    a.set_ylabel("tip z [mm]")
    a.set_aspect("equal", adjustable="datalim")
    a.set_title("tip path, theta from -90 to 90 deg", fontsize=10)
    a.legend(fontsize=8, loc="lower center")
    a.grid(alpha=0.3)
    b = axes[1]
    b.plot(theta_deg, 1e3 * (x_r - x_0), color="C0", label="horizontal (with r) - (without)")
    b.plot(theta_deg, 1e3 * (z_r - z_0), color="C1", label="z (with r) - z (without)")
    b.set_xlabel("theta [deg]")
    b.set_ylabel("tip position difference [mm]")
    b.set_title("effect of the offset r", fontsize=10)
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    if data_fit:
        c = axes[2]
        for j, (name, t, meas, pred) in enumerate(data_fit[:6]):
            c.plot(t, meas[0], color="0.6", lw=1.6, label="measured" if j == 0 else None)
            c.plot(t, pred[0], color=f"C{j % 10}", lw=0.8, label=f"model, {name}")
        c.set_xlabel("t [s]")
        c.set_ylabel("horizontal tip position / L [-]")
        c.set_title("rig data: predicted vs measured tip position", fontsize=10)
        c.legend(fontsize=7)
        c.grid(alpha=0.3)
    return fig


# --------------------------------------------------------------------------- 3 identification
@no_mathtext
def identification_page(result) -> Figure:
    fig = _page(None)
    result.plot(fig)
    fig.suptitle("3  Identification of k, d, alpha (Fig 5 analogue)", fontsize=14, fontweight="bold")
    return fig


# --------------------------------------------------------------------------- 4 margins
@no_mathtext
def margins_page(mt, corner_rows: list[dict], worst: str, theta0_deg: float) -> Figure:
    fig = _page(f"4  Loop margins, SMCWNDOS (Normal mode), loop broken at u: nominal and worst corner\n"
                f"({worst}) at {theta0_deg:g} deg")
    top, bottom = fig.subfigures(2, 1, height_ratios=[1.35, 1.0])
    gs = top.add_gridspec(2, 2, width_ratios=[1.5, 1.0])
    a_mag = top.add_subplot(gs[0, 0])
    a_ph = top.add_subplot(gs[1, 0], sharex=a_mag)
    a_ny = top.add_subplot(gs[:, 1])
    plants = ["nominal"] if worst == "nominal" else ["nominal", worst]
    mt.plot(plants=plants, theta0_deg=theta0_deg, ax=(a_mag, a_ph, a_ny))
    a_ny.set_xlabel("Re L [-]")
    a_ny.set_ylabel("Im L [-]")
    a_ny.set_title("Nyquist; dashed: disk margin, +: -1", fontsize=9)
    a_mag.legend(fontsize=7, loc="lower left")
    a_mag.grid(alpha=0.3, which="both")
    a_ph.grid(alpha=0.3, which="both")
    a_mag.tick_params(labelbottom=False)
    ax = bottom.add_subplot(1, 1, 1)
    ax.axis("off")
    head = ["corner", "status", "PM [deg]", "GM [dB]", "delay m. [ms]", "crossover [Hz]", "|1+L| min [-]",
            "disk m. [-]", "disk GM [dB]", "disk PM [deg]"]
    cells = [[r["plant"], r["status"], _fmt(r["phase_margin_deg"], ".1f"), _fmt(r["gain_margin_db"], ".1f"),
              _fmt(None if r["delay_margin_s"] is None else 1e3 * r["delay_margin_s"], ".1f"),
              _fmt(r["crossover_hz"], ".2f"), _fmt(r["stability_margin"], ".2f"), _fmt(r["disk_margin"], ".2f"),
              _fmt(r["disk_gain_margin_db"], ".1f"), _fmt(r["disk_phase_margin_deg"], ".1f")]
             for r in corner_rows]
    tab = ax.table(cellText=cells, colLabels=head, loc="center", cellLoc="center")
    tab.auto_set_font_size(False)
    tab.set_fontsize(8)
    tab.scale(1.0, 1.25)
    for (i, _j), cell in tab.get_celld().items():
        if i == 0:
            cell.set_facecolor("#dddddd")
        elif cells[i - 1][0] == worst:
            cell.set_facecolor("#fde0dd")
    ax.set_title("smallest margins over the operating points, per corner of the uncertainty box "
                 "(worst corner shaded)", fontsize=9)
    return fig


# --------------------------------------------------------------------------- 5-6 tracking
@no_mathtext
def tracking_page(number: int, scenario_name: str, runs: list, p_max_psi: float, gains) -> Figure:
    """``runs``: [(label, CosimResult)] in Table 2 order; one column per controller."""
    fig = _page(f"{number}  Tracking, '{scenario_name}' scenario: designed gains, one column per controller")
    axes = fig.subplots(3, len(runs), sharex=True, squeeze=False)
    for j, (label, res) in enumerate(runs):
        tr = res.trace
        t = tr["t_s"]
        colour = CONTROLLER_COLOURS[label]
        a0, a1, a2 = axes[:, j]
        if label == "smcwndos":
            shade_modes(a0, t, tr["mode"])
        a0.plot(t, tr["theta_ref_deg"], color="k", lw=0.8, ls="--", label="reference")
        a0.plot(t, tr["theta_deg"], color=colour, lw=1.0, label="theta")
        ob = res.scenario.obstacle
        if ob is not None:
            a0.axhline(ob.angle_deg, color="0.4", lw=0.6, ls=":", label="plate")
            a0.axvline(ob.remove_at_s, color="0.4", lw=0.6, ls=":")
        a0.set_title(CONTROLLER_LABELS[label] + ("  DIVERGED" if res.status != "ok" else ""), color=colour, fontsize=11,
                     fontweight="bold")
        for k, ls in zip((1, 2, 3), PRESSURE_STYLES):
            a1.plot(t, tr[f"p_{k}_psi"], color=colour, lw=0.9, ls=ls, label=f"p{k}")
        a1.axhline(p_max_psi, color="k", lw=0.8, label="limit")
        a1.set_ylim(0, 1.08 * p_max_psi)
        a2.plot(t, tr["delta_hat"], color=colour, lw=0.9, alpha=0.5 if label == "smcwndos" else 1.0,
                label="Delta_hat")
        if label == "smcwndos":
            # the thresholds are compared with the evidence D (Delta_hat less the learnt mismatch, signed
            # towards the path), not with Delta_hat: draw what the mode machine reads
            a2.plot(t, tr["evidence_nm"], color="k", lw=0.9, label="evidence D")
            a2.axhline(gains.modes.delta_th1_nm, color="k", lw=0.7, ls="--", label="delta_th1")
            a2.axhline(gains.modes.delta_th2_nm, color="k", lw=0.7, ls=":", label="delta_th2")
            a2.legend(fontsize=7, loc="upper right")
        a2.set_xlabel(TIME_LABEL)
        if j == 0:
            a0.set_ylabel(THETA_LABEL)
            a1.set_ylabel(PRESSURE_LABEL)
            a2.set_ylabel(TORQUE_LABEL)
            a1.legend(fontsize=7, loc="upper right", ncol=2)
            a2.legend(fontsize=7, loc="upper right")
        if j == 0:
            a0.legend(fontsize=7, loc="upper right")
        for a in (a0, a1, a2):
            a.grid(alpha=0.3)
            a.tick_params(labelsize=8)
    for (label, res), a in zip(runs, axes[2]):
        shown = [res.trace["delta_hat"]] + ([res.trace["evidence_nm"]] if label == "smcwndos" else [])
        hi = max(max(float(np.max(x)) for x in shown), 1.5 * gains.modes.delta_th1_nm)
        lo = min(min(float(np.min(x)) for x in shown), -0.5 * gains.modes.delta_th1_nm)
        a.set_ylim(lo - 0.05 * (hi - lo), hi + 0.15 * (hi - lo))
        if label == "smc":
            a.text(0.5, 0.5, "no observer (Delta_hat = 0)", transform=a.transAxes, ha="center", fontsize=8)
    handles = [Patch(color=MODE_COLOURS[m], alpha=MODE_ALPHA, label=f"SMCWNDOS {m}") for m in ("compliant", "recovery")]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=8)
    return fig


# --------------------------------------------------------------------------- 7 table 2
TABLE2_HEAD = ["controller", "scenario", "NP [-]", "MPO [deg]", "RMSE [deg]", "detection delay [s]",
               "max pressure [psi]", "chatter [deg]"]


@no_mathtext
def table2_page(rows: list[dict], claims: list[dict] | None = None, floor_deg: float = 0.0,
                excluded: dict | None = None, smc_eta: dict | None = None, failures: list | None = None,
                thresholds: dict | None = None, baseline_divergences: list | None = None) -> Figure:
    """Table 2 on the nominal plant, then the draft's claims as PASS/FAIL on the nominal plant, every feasible
    corner and the lab fabric (``claims``: [{"plant", claim: bool | None}]), with the MPO floor, SMC's eta and
    what set SMCWNDOS's thresholds (``thresholds``: e_th_deg, delta_th1_nm, delta_th1_nm_s_deg, delta_push_nm,
    delta_push_nm_s_deg, margin, nominal_error_deg, max_evidence_nm, evidence_case)."""
    fig = _page("7  Table 2: the draft's claims on the nominal plant, the feasible corners and the lab fabric")
    gs = fig.add_gridspec(3, 1, height_ratios=[1.0, 1.25, 0.45])
    ax = fig.add_subplot(gs[0])
    ax.axis("off")
    head = ("controller", "scenario", "NP [-]", "MPO [deg]", "RMSE [deg]", "detect delay [s]", "sat [-]",
            "steady err [deg]", "status")
    cells = []
    for r in rows:
        onset, det = r.get("contact_onset_s"), r.get("contact_detected_s")
        delay = None if onset is None or det is None else det - onset
        cells.append([CONTROLLER_LABELS[r["controller"]], r["scenario"], _fmt(r["np"]), _fmt(r["mpo_deg"]),
                      _fmt(r["rmse_deg"]), _fmt(delay), _fmt(r.get("saturation_fraction")),
                      _fmt(r.get("steady_error_deg")),
                      r.get("status", "ok") if r.get("status", "ok") == "ok" else r["status"].upper()])
    tab = ax.table(cellText=cells, colLabels=head, loc="center", cellLoc="center")
    tab.auto_set_font_size(False)
    tab.set_fontsize(8)
    tab.scale(1.0, 1.3)
    for (i, j), cell in tab.get_celld().items():
        if i == 0:
            cell.set_facecolor("#dddddd")
        elif j == 0:
            cell.get_text().set_color(CONTROLLER_COLOURS[rows[i - 1]["controller"]])
    ax.set_title("nominal plant; NP: mean max chamber pressure / limit from the first touch to the removal; MPO: "
                 "overshoot after the removal; steady err: mean |e| over the hold's last 5 s", fontsize=8)
    ax2 = fig.add_subplot(gs[1])
    ax2.axis("off")
    claims = claims or []
    if claims:
        names = [k for k in claims[0] if k != "plant"]
        ccells = [[c["plant"]] + ["-" if c[k] is None else ("PASS" if c[k] else "FAIL") for k in names]
                  for c in claims]
        t2 = ax2.table(cellText=ccells, colLabels=["plant", *[n.replace(" (ties", "\n(ties") for n in names]],
                       loc="center", cellLoc="center")
        t2.auto_set_font_size(False)
        t2.set_fontsize(7)
        t2.scale(1.0, 1.25)
        for (i, j), cell in t2.get_celld().items():
            if i == 0:
                cell.set_facecolor("#dddddd")
                cell.set_height(cell.get_height() * 1.8)
            elif j > 0:
                txt = cell.get_text().get_text()
                cell.set_facecolor("#c8efc8" if txt == "PASS" else "#f6c4c4" if txt == "FAIL" else "white")
    ax2.set_title(f"the draft's claims (PASS/FAIL; '-': a run diverged); MPO ties below the resolution floor "
                  f"{floor_deg:.3g} deg (the largest MPO of the free runs: noise, nothing pushes)", fontsize=8)
    ax3 = fig.add_subplot(gs[2])
    ax3.axis("off")
    lines = []
    if smc_eta:
        lines.append(f"SMC as the draft designs it: eta from eq 14 (corrected factor 1/(1 - alpha_m)) over the "
                     f"declared box, median {smc_eta['median']:.4g}, max {smc_eta['max']:.4g} rad/s2 along the "
                     f"reference:")
        lines.append(f"  a relay of about +-{smc_eta['push_psi']:.3g} psi around u_eq at the hold, so NP(SMC) "
                     "follows the box (a narrow box: a small push, a low NP).")
        lines.append("  box: " + smc_eta["box"][:150])
    for name, why in (excluded or {}).items():
        lines.append(f"excluded {name}: {why}")
    if thresholds:
        # why SMCWNDOS detects when it does: contact needs |e| > e_th and the evidence above th1 (or above
        # Delta_push whatever the error), both lines in the path's speed set by the envelope's free motion
        lines.append(f"SMCWNDOS declares contact when |e| > e_th = {thresholds['e_th_deg']:.3g} deg and the evidence "
                     f"> th1 = {thresholds['delta_th1_nm']:.3g} + {thresholds['delta_th1_nm_s_deg']:.3g} x speed, or "
                     f"> Delta_push = {thresholds['delta_push_nm']:.3g} + {thresholds['delta_push_nm_s_deg']:.3g} x "
                     "speed [N.m; the path's speed in deg/s]")
        lines.append(f"  set by the free motion: {thresholds['margin']:g} x the nominal plant's error "
                     f"({thresholds['nominal_error_deg']:.3g} deg) and the largest evidence "
                     f"({thresholds['max_evidence_nm']:.3g} N.m, in {thresholds['evidence_case']}), floors "
                     "(docs/design.md)")
    if failures:
        lines.append(f"design verification: {len(failures)} failed criteria, e.g. {failures[0]['error'][:110]}")
    for b in (baseline_divergences or [])[:2]:
        lines.append(f"baseline diverged (not a criterion): {b['controller']} at {b['plant']}: {b['error'][:110]}")
    ax3.text(0.0, 1.0, "\n".join(lines[:12]), va="top", ha="left", fontsize=7, family="monospace",
             transform=ax3.transAxes, color="#b00000" if failures else "black")
    return fig


# --------------------------------------------------------------------------- 8 chattering
@no_mathtext
def chatter_page(rows: list[dict], df_pred, relay_pred, theta0_deg: float) -> Figure:
    """``rows``: [{"source", "amplitude_deg", "frequency_hz", "colour"}]."""
    fig = _page(f"8  SMC chattering at the {theta0_deg:g} deg hold: predictions vs co-simulation")
    gs = fig.add_gridspec(2, 2)
    a_amp = fig.add_subplot(gs[0, 0])
    a_f = fig.add_subplot(gs[0, 1])
    names = [(r["source"].replace("co-sim ", "co-sim\n").replace("describing function", "describing\nfunction")
              .replace("sampled relay", "sampled\nrelay")) + f"\nnoise {r.get('noise', '?')}" for r in rows]
    cols = [r["colour"] for r in rows]
    a_amp.bar(names, [r["amplitude_deg"] or 0.0 for r in rows], color=cols)
    a_amp.set_ylabel("chatter amplitude [deg]")
    a_amp.set_title("amplitude (co-simulation: half the 1-99 % range of the error)", fontsize=9)
    a_f.bar(names, [r["frequency_hz"] if r.get("frequency", "") != "none" and r["frequency_hz"] else 0.0
                    for r in rows], color=cols)
    a_f.set_ylabel("chatter frequency [Hz]")
    a_f.set_title("frequency ('none': no peak, or the peak at the analysis floor)", fontsize=9)
    for a in (a_amp, a_f):
        a.tick_params(axis="x", labelsize=6)
        a.grid(alpha=0.3, axis="y")
        for i, r in enumerate(rows):
            if a is a_amp:
                a.annotate(_fmt(r["amplitude_deg"], ".3g"), (i, r["amplitude_deg"] or 0.0), ha="center",
                           va="bottom", fontsize=7)
            else:
                a.annotate(r.get("frequency", _fmt(r["frequency_hz"], ".3g")), (i, r["frequency_hz"] or 0.0),
                           ha="center", va="bottom", fontsize=7)
    a_df = fig.add_subplot(gs[1, 0])
    if df_pred is not None and df_pred.frequency_hz is not None:
        df_pred.plot(ax=a_df)
        a_df.set_xlabel("Re [rad/s per psi]")
        a_df.set_ylabel("Im [rad/s per psi]")
        a_df.legend(fontsize=7, loc="lower left")
        a_df.set_title("describing function: G(jw) and -1/N(A)", fontsize=9)
    else:
        a_df.axis("off")
        a_df.text(0.5, 0.5, "describing function: no limit cycle predicted", ha="center", va="center")
    sub = gs[1, 1].subgridspec(2, 1)
    a_t = fig.add_subplot(sub[0])
    a_u = fig.add_subplot(sub[1], sharex=a_t)
    d = relay_pred.details
    t, th, u = d["t"], d["theta_deg"], d["u"]
    sel = t < t[0] + 0.5
    a_t.plot(t[sel], th[sel], ".-", color="0.35", ms=3)
    a_t.set_ylabel("theta - theta0 [deg]")
    a_u.step(t[sel], u[sel], where="post", color="0.35")
    a_u.set_ylabel("u applied [psi]")
    a_u.set_xlabel("t [s]")
    a_t.set_title(f"sampled relay, noise-free cycle (0.5 s): {_fmt(relay_pred.amplitude_deg, '.3g')} deg with noise, "
                  f"{_fmt(relay_pred.frequency_hz, '.3g')} Hz", fontsize=9)
    a_t.tick_params(labelbottom=False)
    for a in (a_t, a_u):
        a.grid(alpha=0.3)
    return fig


# --------------------------------------------------------------------------- 9 robustness
@no_mathtext
def robustness_page(samples: list[dict], lab: list[dict], n: int, seed: int, spec=None,
                    excluded: dict | None = None) -> Figure:
    """Histograms of the box's samples and corners against the spec's limits, on fixed axes (the limit
    inside the axis, values beyond it piled in the last bin), and the counts."""
    fig = _page(f"9  Robustness: SMCWNDOS, {n} plants drawn from the box + its corners (seed {seed}) + lab fabric")
    gs = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.0, 0.6])
    ok = [s for s in samples if s["status"] == "ok"]
    lab_obj = next((r for r in lab if r.get("scenario") == "object" and r.get("controller") == "smcwndos"), None)
    mpo_lim = getattr(spec, "mpo_deg", 0.5)
    det_lim = getattr(spec, "detect_s", 1.0)
    rec_lim = getattr(spec, "recover_s", 10.0)
    panels = (("np", "NP [-]", (0.0, 1.0), None),
              ("mpo_deg", "MPO [deg]", (0.0, 4 * mpo_lim), mpo_lim),
              ("detection_delay_s", "detection delay [s]", (0.0, 4 * det_lim), det_lim),
              ("back_s", "back within 0.5 deg after removal [s]", (0.0, 2 * rec_lim), rec_lim))
    for s in ok:
        s["back_s"] = None if s.get("recovered_s") is None else s["recovered_s"] - 22.0
    for k, (key, unit, (lo, hi), limit) in enumerate(panels):
        a = fig.add_subplot(gs[k // 2, k % 2])
        vals = np.array([s[key] for s in ok if s.get(key) is not None], dtype=float)
        missing = sum(1 for s in ok if s.get(key) is None)
        if vals.size:
            a.hist(np.clip(vals, lo, hi), bins=np.linspace(lo, hi, 21), color=CONTROLLER_COLOURS["smcwndos"],
                   alpha=0.75, edgecolor="white", label=f"{vals.size} plants")
        if limit is not None:
            a.axvline(limit, color="#b00000", lw=1.5, label=f"spec limit {limit:g}")
        if lab_obj is not None and lab_obj.get(key.replace("back_s", "recovered_s")) is not None:
            v = lab_obj[key] if key != "back_s" else lab_obj["recovered_s"] - 22.0
            a.axvline(min(max(v, lo), hi), color="k", ls="--", lw=1.2, label=f"lab fabric {v:.3g}")
        a.set_xlim(lo, hi)
        a.set_xlabel(unit + (f"  ({missing} none)" if missing else ""))
        a.set_ylabel("plants [-]")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    ax = fig.add_subplot(gs[2, :])
    ax.axis("off")
    diverged = [s for s in samples if s["status"] != "ok"]
    false = [s for s in samples if s.get("false_detection")]
    lines = [f"{len(samples)} plants ({n} drawn, 8 corners): {len(ok)} ok, {len(diverged)} diverged on 'object'; "
             f"{len(false)} false detections on 'free' (left Normal without a plate).",
             "axes fixed by the spec (values beyond the axis counted in the last bin), not autoscaled."]
    for d in diverged[:3]:
        why = str(d.get("error") or "")
        lines.append(f"DIVERGED {d.get('id', d['index'])}: k = {d['k']:.4g}, d = {d['d']:.4g}, alpha = "
                     f"{d['alpha']:.4g}: {why[:60] + ('...' if len(why) > 60 else '')}")
    if excluded:
        lines.append(f"infeasible corners (the design excludes them; here they are run and counted): "
                     f"{', '.join(excluded)}")
    ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", fontsize=8, family="monospace",
            transform=ax.transAxes)
    return fig
