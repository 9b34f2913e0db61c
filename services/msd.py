"""`kfbank msd FILE.mcap --out DIR`: the gap workflow on a recording; never reads /truth."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from kfbank import ConfigError, KfbankError
from kfbank._samples import RejectedPayload, decode_sample
from kfbank.models import hypotheses_to_data, make_engine, model_from_data, noise_spec
from kfbank.msd import WIDENED, analyze, effect_hypotheses, on_grid

from ._noise import engine_for_recording, noise_of
from .recording import iter_messages

__all__ = ["run_msd"]


REJECT_REASONS_KEPT = 5  # distinct reasons for rejected samples in the report
GAPS_KEPT = 10  # gaps in the samples' times listed in the report


def load_arrays(path, model):
    """(t, u, y, dt, account) from the recording's ``/samples``: the valid samples' times,
    inputs and outputs (NaN where a channel is missing) on the grid of the sample time dt
    (the median interval; ``kfbank.msd.on_grid``: a gap's outputs NaN, its inputs
    interpolated), and {"count", "reasons"}: the payloads that are not valid samples, left
    out (the first ``REJECT_REASONS_KEPT`` distinct reasons), with on_grid's "missing",
    "gaps" and "duplicates", and "reordered": the samples logged after a later one, put in
    the order of their times."""
    ins = tuple(c.name for c in model.inputs)
    outs = tuple(c.name for c in model.outputs)
    S = []
    rejected = {"count": 0, "reasons": []}
    for _topic, _lt, _pt, data in iter_messages(path, ["/samples"]):
        try:
            S.append(decode_sample(data, stand=None, inputs=ins, outputs=outs))
        except RejectedPayload as exc:
            rejected["count"] += 1
            if str(exc) not in rejected["reasons"] and len(rejected["reasons"]) < REJECT_REASONS_KEPT:
                rejected["reasons"].append(str(exc))
    if len(S) < 100:
        raise KfbankError(f"{path}: {len(S)} valid samples, too few for the gap workflow")
    t = np.array([s.t for s in S])
    late = int(np.count_nonzero(t < np.maximum.accumulate(t)))  # logged after a later sample
    if late:
        S = [S[i] for i in np.argsort(t, kind="stable")]
        t = np.array([s.t for s in S])
    u = np.array([[np.nan if s.u.get(n) is None else s.u[n] for n in ins] for s in S], float)
    y = np.array([[np.nan if s.y.get(n) is None else s.y[n] for n in outs] for s in S], float)
    dt = float(np.round(np.median(np.diff(t)), 9))
    t, u, y, filled = on_grid(t, u, y, dt)
    return t, u, y, dt, {**rejected, **filled, "reordered": late}


def model_terms(base: str, kept: list, effects: list) -> tuple[list, list]:
    """The terms of model.json: those of the model analysed (``kept``) and each found
    effect (report.json's dicts) that a model file can hold, the model file's loader
    deciding (``model_from_data``: a lag whose time constant would not be positive, a
    reading that leads the model, cannot be). Returns (terms, the effects left out with
    the loader's reason)."""
    terms, refused = list(kept), []
    for e in effects:
        term = {k: e[k] for k in ("equation", "kind", "term", "coefficient", "unit", "t_change", "monomials",
                                  "variable", "knots") if k in e}
        try:
            model_from_data({"base": base, "terms": terms + [term]}, "model.json")
        except ConfigError as exc:
            refused.append({"term": e["term"], "equation": e["equation"], "reason": str(exc)})
            continue
        terms.append(term)
    return terms, refused


def run_msd(path, out_dir, *, alpha: float = 1e-6, criterion: str = "f", grid_s: float = 10.0,
            model_path=None, noise: str | None = None) -> dict:
    """The gap workflow on a recording, from the reference engine or from a model file
    (an earlier run's model.json: its terms are kept and written again with the new ones).
    ``noise``: the sensor noise profile; default: the recording's (a kfbank node's or
    ``kfbank simulate``'s), else the one its readings' noise fits, else the model file's,
    else test-stand (``services._noise.engine_for_recording``; the report's ``noise``)."""
    model = make_engine(model_path)  # its channels, the same in every noise profile
    out = Path(out_dir)
    try:  # before the work: a bad output path fails at once
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise KfbankError(f"cannot create {out}: {exc.strerror}") from None
    t, u, y, dt, account = load_arrays(path, model)
    model, noise_account = engine_for_recording(path, model_path, noise, t, y)
    result = analyze(model, t, u, y, dt=dt, alpha=alpha, criterion=criterion, grid_s=grid_s)
    rep = result.to_dict()
    rep["recording"] = str(path)
    rep["sampling"] = {"samples": int(len(t)) - account["missing"], "dt": dt, "missing": account["missing"],
                       "gaps": [[round(a, 6), round(b, 6)] for a, b in account["gaps"][:GAPS_KEPT]],
                       "duplicates": account["duplicates"], "reordered": account["reordered"],
                       "rejected": account["count"], "rejected_reasons": account["reasons"]}
    rep["model"] = {"name": model.name, "digest": model.digest(), "noise": noise_of(model)}
    rep["noise"] = noise_account
    found = effect_hypotheses(model, result.effects)
    # the model file: the base model plus the terms found, and the bank to run with them
    # (the default hypotheses plus each found change): `kfbank replay --hypotheses` and
    # `kfbank node --hypotheses` load it as a hypothesis file
    base = getattr(model, "base", model)
    terms, rep["not_in_model"] = model_terms(base.name, list(getattr(model, "terms", [])), rep["effects"])
    augmented = {"base": base.name, "base_digest": base.digest(), "noise": noise_spec(model), "terms": terms,
                 "hypotheses": hypotheses_to_data(model.default_hypotheses() + found)["hypotheses"]}
    rep["hypotheses_added"] = [h.name for h in found]
    (out / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
    (out / "model.json").write_text(json.dumps(augmented, indent=1) + "\n")
    (out / "report.md").write_text(report_md(rep, path))
    write_plots(result, out / "plots")
    return rep


def report_md(rep: dict, path) -> str:
    """report.md: the report (report.json's dict) in words."""
    lines = [f"# Gap report: {path}", ""]
    sm = rep.get("sampling")
    if sm:
        lines += [f"{sm['samples']} samples every {sm['dt']:g} s"
                  + (f"; {sm['missing']} missing in {len(sm['gaps'])}{'+' if len(sm['gaps']) >= GAPS_KEPT else ''} "
                     "gaps (" + ", ".join(f"{a:.3f} .. {b:.3f} s" for a, b in sm["gaps"]) + "), the filter predicting "
                     "across them" if sm["missing"] else "")
                  + (f"; {sm['duplicates']} on a time an earlier sample took, left out" if sm["duplicates"] else "")
                  + (f"; {sm['reordered']} logged after a later one, put in time order" if sm["reordered"] else "")
                  + (f"; {sm['rejected']} payloads rejected and left out (" + "; ".join(sm["rejected_reasons"]) + ")"
                     if sm["rejected"] else "") + ".", ""]
    if (rep.get("noise") or {}).get("warning"):
        lines += [f"**Warning:** {rep['noise']['warning']}.", ""]
    if not rep["effects"]:
        lines.append("No effect found: the model explains the data within noise.")
    for e in rep["effects"]:
        lines.append(f"- **{e['label']}**: `{e['term']}` in `{e['equation']}`, coefficient {e['coefficient']:.4g} "
                     f"{e['unit']} (95 % {e['ci95'][0]:.4g} .. {e['ci95'][1]:.4g}), F = {e['f_ratio']:.1f}"
                     + (f"; change time 95 % {e['t_change_ci95'][0]:.2f} .. {e['t_change_ci95'][1]:.2f} s"
                        if e.get("t_change_ci95") else ""))
        oe = e.get("output_error")
        if oe:
            lines.append(f"  - output-error fit (open-loop simulation): {oe['coefficient']:.4g} {e['unit']} "
                         f"(95 % {oe['ci95'][0]:.4g} .. {oe['ci95'][1]:.4g})"
                         + (f" from {oe['t_change']:.2f} s" if oe.get("t_change") is not None else ""))
        la = e.get("look_alike")
        if la:
            head = (f"  - closest look-alike: `{la['term']}` in `{la['equation']}` ({la['coefficient']:.4g} "
                    f"{la['unit']}), ")
            if la.get("own_state_prior") is not None:
                lines.append(head + f"fits better by {-la['delta_chi2']:.1f} in chi-square, less than the "
                             f"{la['own_state_prior']:.1f} a polynomial in another state than the equation's own "
                             "must win by (the data hardly tell them apart)")
            else:
                lines.append(head + f"fits worse by {la['delta_chi2']:.1f} in chi-square"
                             + (" (the data hardly tell them apart)" if la["delta_chi2"] < 10 else ""))
    for nm in rep["not_in_model"]:
        lines += ["", f"Not written to `model.json`: `{nm['term']}` in `{nm['equation']}` ({nm['reason']})."]
    if rep["hypotheses_added"]:
        lines += ["", "Added to the bank in `model.json` (load it with `--hypotheses`): "
                      + ", ".join(f"`{n}`" for n in rep["hypotheses_added"]) + "."]
    dis = rep["disagreement"]["channels"]
    if dis:
        lines += ["", f"Where the model disagrees with the data (innovations above the noise, "
                      f"family-wise level {rep['disagreement']['alpha']} per channel; ratio: rms over noise):", ""]
        for ch, d in dis.items():
            parts = [f"{w['t_start']:.1f}-{w['t_end']:.1f} s (x{w['rms_ratio']:.2f})" for w in d.get("windows", [])]
            parts += [f"operating point {b['lo']:g}-{b['hi']:g} (x{b['rms_ratio']:.2f})" for b in d.get("operating_points", [])]
            lines.append(f"- {ch}: " + ", ".join(parts))
    lines += ["", "| channel | innovation gap before | after | output error before | after |", "|---|---|---|---|---|"]
    for ch, g in rep["gap"].items():
        lines.append(f"| {ch} | {g['before']:.4g} | {g['after']:.4g} | {g['output_error_before']:.4g} "
                     f"| {g['output_error_after']:.4g} |")
    sel = rep["selection"]
    lines += ["", f"Selection: criterion `{sel['criterion']}`" + (f" at level {sel['alpha']:g}" if sel["alpha"] else "")
              + f" (partial F to enter and to stay: {sel['entry_f']:.3g}); {rep['candidates']} candidate terms."]
    if sel.get("alternative_to"):
        lines.append("A first analysis found " + ", ".join(f"`{a}`" for a in sel["alternative_to"])
                     + "; without the largest of them the terms above explained the data as well with fewer.")
    for ch, c in (sel.get("coloured_noise") or {}).items():
        lines.append(f"Coloured sensor noise on {ch}: its reading wanders by {c['sigma']:.3g} {c['unit']} rms with a "
                     f"time constant of {c['time_constant_s']:.3g} s beside its white noise; the analysis is by GLS "
                     f"(the wander a state of a filter that whitens the innovations and every candidate).")
    v = rep["validation"]
    lines += ["", f"Validation segment {v['t_start']} .. {v['t_end']} s (not used for fitting); "
                  f"whiteness of the residual (Ljung-Box p"
                  + (", through the wander's filter" if sel.get("coloured_noise") else "")
                  + f"): {v['whiteness_p']:.3f}."]
    if v.get("late_disagreement") is not None and v.get("late_fitted"):
        lines[-1] += (f" The fit segment reaches past the usual 70 % of the recording: a channel first "
                      f"disagrees at {v['late_disagreement']:.1f} s and goes on disagreeing to the end.")
    elif v.get("late_disagreement") is not None:
        lines[-1] += (f" A channel first disagrees at {v['late_disagreement']:.1f} s and goes on disagreeing to "
                      f"the end, too close to the end to fit and validate (under 10 s): not analysed.")
    if v.get("refit_for"):
        r = v["refit_for"]
        lines[-1] += (f" The fit segment reaches past the usual 70 % of the recording: a first analysis found "
                      f"`{r['term']}` in `{r['equation']}` at {r['t_change']:.2f} s, {r['fit_s']:.1f} s before the "
                      f"end of its fit segment, and its terms (" + ", ".join(f"`{x}`" for x in r["first_found"])
                      + f") widened the gap on the validation segment ({', '.join(r['widened'])}); the terms above "
                      f"are from the fit on to halfway between that change and the end.")
    if v.get("widened"):
        lines[-1] += (f" **The terms found widen the gap on the validation segment** ({', '.join(v['widened'])}: "
                      f"innovation rms more than {WIDENED:g} times the model's): they do not describe the data "
                      f"there; see the table above.")
    return "\n".join(lines) + "\n"


def write_plots(result, directory: Path) -> list[Path]:
    """The gap before/after per channel, the criteria against the number of terms (the
    seed's Fig. 3), the residual with the chosen change times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    s = result.series
    t, before, after, sd = s["t"], s["before"], s["after"], s["sd"]
    written = []
    # 1. gap per channel, before and after (innovations in channel units, smoothed over 1 s)
    n = len(s["channels"])
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.6 * n), sharex=True)
    win = max(1, int(round(1.0 / max(np.median(np.diff(t)), 1e-9))))
    kernel = np.ones(win) / win
    for j, (ax, ch) in enumerate(zip(np.atleast_1d(axes), s["channels"])):
        ax.plot(t, np.convolve(before[:, j] * sd[:, j], kernel, "same"), lw=0.8, label="before")
        ax.plot(t, np.convolve(after[:, j] * sd[:, j], kernel, "same"), lw=0.8, label="after")
        ax.set_ylabel(ch)
        for e in result.effects:
            if e.t_change is not None:
                ax.axvline(e.t_change, color="k", lw=0.6, ls="--")
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    fig.suptitle("innovation of the nominal filter (1 s mean): before and after the found terms")
    fig.tight_layout()
    p = directory / "gap.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(p)
    # 2. criteria against the number of terms
    if result.path:
        k = np.array([r["k"] for r in result.path])
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for key in ("aic", "bic"):
            ax.plot(k, [r[key] for r in result.path], "o-", label=key.upper())
        ax.plot(k, [r["n"] * math.log(r["pse"]) for r in result.path], "^-", label="n ln PSE")
        if "pse_holdout" in result.path[0]:
            ax.plot(k, [r["n"] * math.log(r["pse_holdout"]) for r in result.path], "v-", label="n ln PSE held out")
        ax2 = ax.twinx()
        ax2.semilogy(k, [r["f_enter"] for r in result.path], "s--", color="gray", label="F to enter")
        ax.set_xlabel("number of terms")
        ax.set_xticks(k)
        ax.legend(loc="upper center")
        ax2.legend(loc="upper right")
        fig.tight_layout()
        p = directory / "criteria.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written
