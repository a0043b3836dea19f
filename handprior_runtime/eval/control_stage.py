"""``handprior eval --controllability``: the control adapters on the prior under test.

Three measurements, written to ``controllability.json``, ``controllability.md`` and
``controllability_fist.png`` in the report folder:

1. Attribute controllability (:mod:`controllability`): the fist tightness measured
   on hands generated at each requested level over the test bodies, at control
   guidance 1, the body guidance (where the body-only branch is not needed) and
   ``control_guidance``, with Spearman correlations; finger spread likewise at
   ``control_guidance``.
2. Text controllability: how often the generated hands match the prompt's hand
   behaviour, for the text adapter on the frozen prior against the prior alone and,
   given ``end_to_end``, against the same architecture trained from scratch with the
   text control on the same labelled subset (``handprior train adapter --end-to-end``).
3. The prior's own metrics (FID, jerk, ...; :mod:`scoring`) through the engine's
   streaming path: with no adapter loaded, with the adapters loaded and every
   session's control off (the hands must be identical), and with controls applied
   (FID and jerk against the prior's; FID also against the real windows of the kind
   asked for, :class:`MatchedReference`); the end-to-end model's likewise. A request
   that names a gesture runs again on the test bodies the generator gave that gesture
   (:func:`gesture_bodies`), next to the prior on the same bodies.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from handprior_runtime.engine.controls import DEFAULT_CONTROL_GUIDANCE, ControlRequest
from handprior_runtime.eval import controllability as ctl
from handprior_runtime.eval import report
from handprior_runtime.eval.motion_embedding import clip_windows, embed_windows
from handprior_runtime.eval.scoring import RESULT_COLUMNS, score

# The controlled runs of the quality table: (label, request, the kind of real windows their
# hands ask for, which they are compared with: a band of calibrated fist tightness and, where the
# request names a gesture, the generator's recorded gesture too); guidance is the stage's.
QUALITY_CONTROLS: tuple[tuple[str, dict, tuple[float, float], tuple[str, ...] | None], ...] = (
    ("fist 0.2", {"attributes": {"fist": 0.2}}, (0.1, 0.3), None),
    ("fist 0.8", {"attributes": {"fist": 0.8}}, (0.7, 0.9), None),
    ("text: clenches both hands into tight fists", {"text": "clenches both hands into tight fists"}, (0.5, 1.0),
     None),
    ("text: waves with the fingers spread open", {"text": "waves with the fingers spread open"}, (0.0, 0.5),
     ("wave",)),
)
WITHIN = 0.10  # FID and jerk with a control applied: at most 10% worse than the prior's
REFERENCE_WINDOWS = 4000  # real training windows the matched FID draws its reference from


class MatchedReference:
    """Real (training) hand windows with their calibrated fist tightness. A control asks for
    hands the data shows less often than its typical ones, so next to the FID against the
    test split (the data's own distribution) a controlled run gets the FID against the real
    windows of the kind it asked for: is it a realistic hand of that kind?"""

    def __init__(self, data_dir: Path, ae, calibration, seed: int) -> None:
        from handprior_runtime.core.constants import L
        from handprior_runtime.data import attributes as attr
        from handprior_runtime.data.captions import window_gestures
        from handprior_runtime.eval.motion_embedding import embed_windows
        from handprior_runtime.eval.scoring import train_window_sample_with_starts

        self.ae = ae
        self.windows, starts = train_window_sample_with_starts(data_dir, REFERENCE_WINDOWS, seed)
        self.gestures = window_gestures(data_dir, starts, L)
        raw = attr.window_attribute("fist", self.windows).numpy()
        cal = calibration or attr.AttributeCalibration.fit("fist", raw)
        self.fist = cal(raw).mean(-1)  # (N,) both hands
        self.emb = embed_windows(ae, self.windows)

    def fid(self, preds: list, band: tuple[float, float] = (0.0, 1.0), size: int | None = None,
            gestures: tuple[str, ...] | None = None) -> tuple[float, int]:
        """(mean over seeds of the FID of ``preds[seed][clip]`` against the reference windows in
        ``band`` and, given ``gestures``, recorded with one of them, how many there are). ``size``:
        a fixed random subset of that many instead (FID grows as the reference shrinks, so rows
        are compared at the same reference size)."""
        from handprior_runtime.eval import metrics as M
        from handprior_runtime.eval.motion_embedding import clip_windows, embed_windows

        lo, hi = band
        keep = (self.fist >= lo) & (self.fist <= hi)
        if gestures is not None:
            keep &= np.array([bool(g & set(gestures)) for g in self.gestures])
        ref = self.emb[keep]
        if size is not None and size < len(ref):
            ref = ref[np.random.default_rng(0).choice(len(ref), size, replace=False)]
        if len(ref) < 2:
            return float("nan"), len(ref)
        per_seed = [M.fid(embed_windows(self.ae, np.concatenate([clip_windows(h) for h in seed])), ref)
                    for seed in preds]
        return float(np.mean(per_seed)), len(ref)


def gesture_bodies(data_dir: Path, gestures: tuple[str, ...], limit: int, max_frames: int | None) -> list:
    """Up to ``limit`` test clips whose hands the generator gave one of ``gestures``, as the
    evaluation's clips (:func:`clips.select_clips`). The data shows a gesture's hands only on
    such bodies (its waves are raised arms), so only there can a request naming it be held
    against real hands of its kind."""
    from handprior_runtime.data.captions import clips_with_gestures
    from handprior_runtime.eval import baselines as BL
    from handprior_runtime.eval.clips import select_clips

    names = clips_with_gestures(data_dir, gestures, "test")
    return select_clips([c for c in BL.load_clips(data_dir, "test") if c.name in names], limit, max_frames)


def _engine(loaded, st, adapters):
    from handprior_runtime.engine.core import Engine, EngineConfig

    return Engine(loaded, EngineConfig(device=st.device, backend="torch", max_wait_ms=0.0, max_batch=256,
                                       threads=st.threads, max_sessions=512, adapters=adapters))


def check(loaded, st) -> None:
    """Refuse, before any work, a stage without an adapter for this prior (or with one for another)."""
    from handprior_runtime.engine.control_adapters import load_controls

    served = load_controls(loaded.meta["checksum"], tuple(st.adapters) or None)
    if not served.adapters:
        raise ValueError("--controllability: no control adapter fits this prior ("
                         + "; ".join(f"{k}: {v}" for k, v in served.unavailable.items())
                         + "); give adapter directories with --adapters")


def run_stage(loaded, data_dir: Path, out: Path, st, clips, seeds, opts, ae, gt_emb, log) -> dict:
    """The stage (see the module docstring); returns its JSON document."""
    from handprior_runtime.eval.generate import generate
    from handprior_runtime.model.checkpoint import load_checkpoint
    from handprior_runtime.model import adapters as ad

    check(loaded, st)
    engine = _engine(loaded, st, tuple(st.adapters) or None)
    served = engine.controls
    # --control-guidance, else each kind's default (engine/controls.py)
    guidance = {kind: default if st.control_guidance is None else float(st.control_guidance)
                for kind, default in DEFAULT_CONTROL_GUIDANCE.items()}
    doc: dict = {"adapters": served.files, "control_guidance": guidance, "windows": st.control_windows}

    # 1. attributes
    la = served.adapters.get("attribute")
    if la is not None:
        scales = sorted({1.0, float(opts.guidance), guidance["attribute"]})  # 1, the body's, the chosen
        fist = [ctl.attribute_controllability(loaded.model, la, data_dir, "fist", num_windows=st.control_windows,
                                              opts=opts, control_scale=s, seed=st.seed, rollout=st.control_rollout)
                for s in scales]
        spread = ctl.attribute_controllability(loaded.model, la, data_dir, "spread", num_windows=st.control_windows,
                                               opts=opts, control_scale=guidance["attribute"], seed=st.seed,
                                               rollout=st.control_rollout)
        doc["attribute"] = [r.to_dict() for r in fist + [spread]]
        if st.plots:
            ctl.plot_attribute_controllability(fist, out / "controllability_fist.png")
        log("attribute: fist Spearman (levels) " + ", ".join(f"{r.spearman_levels:.2f} at cs {s:g}"
                                                              for r, s in zip(fist, scales)))

    # 2. text
    lt = served.adapters.get("text") if served.available("text") else None
    if lt is not None:
        text = ctl.text_controllability(loaded.model, lt, data_dir, num_windows=st.control_windows, opts=opts,
                                        control_scale=guidance["text"], seed=st.seed, rollout=st.control_rollout)
        doc["text"] = text.to_dict()
        if st.end_to_end:
            e2e_prior = load_checkpoint(Path(st.end_to_end) / "prior")
            e2e_adapter = ad.load_adapter(Path(st.end_to_end) / "adapter", e2e_prior.meta["checksum"])
            e2e = ctl.text_controllability(e2e_prior.model, e2e_adapter, data_dir, num_windows=st.control_windows,
                                           opts=opts, control_scale=guidance["text"], seed=st.seed,
                                           rollout=st.control_rollout)
            doc["text_end_to_end"] = dict(e2e.to_dict(), run=str(st.end_to_end), step=e2e_adapter.meta.get("step"))
        log(f"text: match rate {text.adapter_match_rate:.2f} (prior alone {text.prior_match_rate:.2f})")

    # 3. the prior's metrics with the adapters. A controlled window runs on the prior's own
    # sampler (the student has no adapters), so every row does, the reference included:
    # a ratio to it then measures the control, not the student against the prior.
    if opts.sampler in ("auto", "distilled"):
        opts = replace(opts, sampler="ddim")
    doc["sampler"] = {"sampler": opts.sampler, "steps": opts.steps, "guidance": opts.guidance}
    rows: dict[str, dict] = {}
    ref = MatchedReference(data_dir, ae, la.calibration.get("fist") if la is not None else None, st.seed)

    def run(label: str, eng, controls=None, band=(0.0, 1.0), gestures=None, on=None, reference=None) -> list:
        """One row; ``on``: (clips, their ground-truth embeddings) other than the evaluation's;
        ``reference``: the prior's row on those clips, which the row's ratios are to."""
        run_clips, run_gt = on or (clips, gt_emb)
        preds, wall = generate(eng, run_clips, seeds, opts, controls=controls)
        matched, n = ref.fid(preds, band, gestures=gestures)
        rows[label] = {**score(preds, run_clips, ae, run_gt),
                       "fps": sum(c.num_frames for c in run_clips) * len(seeds) / wall, "fid_matched": matched,
                       "matched_band": list(band), "matched_gestures": list(gestures or ()), "matched_windows": n}
        if on is not None:
            rows[label]["bodies"] = len(run_clips)
        if reference is not None:
            rows[label]["reference"] = reference
        if gestures is not None and on is None:  # the same band without the gesture, as before gestures counted
            rows[label]["fid_band_only"], rows[label]["band_only_windows"] = ref.fid(preds, band)
        log(f"quality, {label}: FID {rows[label]['fid']:.3f} (matched {matched:.3f}), jerk {rows[label]['jerk']:.4f}")
        return preds

    bare_engine = _engine(loaded, st, ())
    bare = run("prior, no adapter loaded", bare_engine)
    off = run("prior, adapters loaded, control off", engine)
    doc["off_max_abs_difference"] = float(max(np.abs(a - b).max() for sa, sb in zip(bare, off) for a, b in zip(sa, sb)))
    usable = [(label, fields, band, gestures) for label, fields, band, gestures in QUALITY_CONTROLS
              if not ("text" in fields and lt is None or "attributes" in fields and la is None)]
    for label, fields, band, gestures in usable:
        run(f"control {label}", engine, ControlRequest(guidance=st.control_guidance, **fields), band, gestures)
    for label, fields, band, gestures in usable:
        bodies = gesture_bodies(data_dir, gestures, len(clips), st.max_frames) if gestures else []
        if not bodies:
            continue
        on = (bodies, embed_windows(ae, np.concatenate([clip_windows(c.hands) for c in bodies])))
        where = f"on {len(bodies)} test bodies that {' / '.join(gestures)}"
        run(f"prior {where}", bare_engine, band=band, gestures=gestures, on=on)
        run(f"control {label}, {where}", engine, ControlRequest(guidance=st.control_guidance, **fields), band,
            gestures, on=on, reference=f"prior {where}")
    if st.end_to_end and lt is not None:  # the from-scratch model's quality, for the text table's last row
        e2e_engine = _engine(e2e_prior, st, (str(Path(st.end_to_end) / "adapter"),))
        run("end-to-end model, no control", e2e_engine)
        for label, fields, band, gestures in usable:
            if "text" in fields:
                run(f"end-to-end model, {label}", e2e_engine, ControlRequest(guidance=st.control_guidance, **fields),
                    band, gestures)
    for m in rows.values():
        if "bodies" in m and "reference" not in m:  # the prior on a gesture's bodies: the reference of the next row
            m["within_10pct"] = None
            continue
        if "reference" in m:  # the prior's hands on the same bodies, against the same real windows
            base = rows[m["reference"]]
            m["prior_fid_matched"] = base["fid_matched"]
            m["fid_matched_vs_prior"] = m["fid_matched"] / base["fid_matched"] if base["fid_matched"] else float("nan")
        else:  # the prior's hands against as many reference windows (any kind) as the row's band holds
            base = rows["prior, no adapter loaded"]
            m["prior_fid_same_size"], _ = ref.fid(bare, size=m["matched_windows"])
            m["fid_matched_vs_prior"] = (m["fid_matched"] / m["prior_fid_same_size"] if m["prior_fid_same_size"]
                                         else float("nan"))
        m["fid_vs_prior"] = m["fid"] / base["fid"] if base["fid"] else float("nan")
        m["jerk_vs_prior"] = m["jerk"] / base["jerk"] if base["jerk"] else float("nan")
        m["within_10pct"] = bool(m["fid_matched_vs_prior"] <= 1 + WITHIN and m["jerk_vs_prior"] <= 1 + WITHIN)
    doc["quality"] = rows
    (out / "controllability.md").write_text(controllability_md(doc))
    report.write_json(out / "controllability.json", doc)
    return doc


def _sampler_words(doc: dict) -> str:
    s = doc["sampler"]
    return f"{s['sampler']} {s['steps']} steps, body guidance {s['guidance']:g}"


def _guidance_words(guidance) -> str:
    if not isinstance(guidance, dict):  # a report written before the per-kind defaults
        return f"{guidance:g}"
    if len(set(guidance.values())) == 1:
        return f"{next(iter(guidance.values())):g}"
    return ", ".join(f"{v:g} for {k}" for k, v in guidance.items())


def _verdict(within: bool | None) -> str:
    return "– (the next row's reference)" if within is None else "yes" if within else "**no**"


def _f(v, pattern: str = "{:.2f}") -> str:
    return report.fmt(v, pattern)


def controllability_md(doc: dict) -> str:
    """controllability.md: the three tables, with what they measure."""
    lines = ["# Control adapters: controllability and the prior's quality with them", ""]
    attrs = doc.get("attribute", [])
    if attrs:
        fist = [r for r in attrs if r["attribute"] == "fist"]
        lines += [
            "## Attribute control (fist tightness)",
            "",
            f"Measured fist tightness (calibrated to [0, 1] by the adapter's own calibration; data/attributes.py) of "
            f"hands generated over {fist[0]['windows']} test bodies, each streamed for "
            f"{fist[0]['settings'].get('rollout')} windows (the first after the ground-truth history is not "
            "measured), mean ± std per requested level; the prior alone on the same bodies and noise for reference.",
            "",
            "| requested level | " + " | ".join(f"measured, control guidance {r['settings']['control_scale']:g}"
                                               for r in fist) + " |",
            "|---:|" + "---:|" * len(fist),
        ]
        for i, level in enumerate(fist[0]["levels"]):
            lines.append(f"| {level:g} | " + " | ".join(f"{r['measured_mean'][i]:.2f} ± {r['measured_std'][i]:.2f}"
                                                      for r in fist) + " |")
        lines += [
            "| prior alone | " + " | ".join(f"{r['prior_mean']:.2f}" for r in fist) + " |",
            "| Spearman, level means | " + " | ".join(_f(r["spearman_levels"]) for r in fist) + " |",
            "| Spearman, every sample | " + " | ".join(_f(r["spearman_samples"]) for r in fist) + " |",
            "",
        ]
        for r in attrs:
            if r["attribute"] != "fist":
                lines += [f"Finger spread at control guidance {r['settings']['control_scale']:g}: measured "
                          + ", ".join(f"{m:.2f}" for m in r["measured_mean"]) + " for requested "
                          + ", ".join(f"{v:g}" for v in r["levels"]) + f" (prior alone {r['prior_mean']:.2f}); "
                          f"Spearman {_f(r['spearman_levels'])} (level means), {_f(r['spearman_samples'])} (samples).",
                          ""]
    text = doc.get("text")
    if text:
        lines += [
            "## Text control",
            "",
            f"How often the generated hands match the prompt's hand behaviour over {text['windows']} test bodies: "
            "a prompt names clenched or open hands, and the measured fist tightness (calibrated on the test split's "
            "own hands) must lie on that side of 0.5. Control guidance "
            f"{text['settings']['control_scale']:g}; the same bodies and noise for every row.",
            "",
            "| Method | match rate | " + " | ".join(f"'{p}'" for p in text["prompts"]) + " |",
            "|---|---:|" + "---:|" * len(text["prompts"]),
            "| Prior alone (no control) | " + f"{text['prior_match_rate']:.2f} | "
            + " | ".join(f"{v['prior_match']:.2f}" for v in text["prompts"].values()) + " |",
            "| **Ours (text adapter on the frozen prior)** | " + f"{text['adapter_match_rate']:.2f} | "
            + " | ".join(f"{v['adapter_match']:.2f}" for v in text["prompts"].values()) + " |",
        ]
        e2e = doc.get("text_end_to_end")
        if e2e:
            lines.append(f"| Ours (end-to-end: from scratch on the same subset, {e2e.get('step')} steps) | "
                         f"{e2e['adapter_match_rate']:.2f} | "
                         + " | ".join(f"{v['adapter_match']:.2f}" for v in e2e["prompts"].values()) + " |")
        lines.append("")
    q = doc.get("quality", {})
    if q:
        cols = [c for c in RESULT_COLUMNS if c[0] != "diversity"] + [("diversity", "Diversity ↑", "{:.3f}")]
        lines += [
            "## The prior's quality with the adapters",
            "",
            "The prior's evaluation (the test clips and seeds of results.md) through the engine's streaming path, "
            f"every row on the prior's own sampler ({_sampler_words(doc)}: controlled windows always run on it, the "
            f"student has no adapters), control guidance {_guidance_words(doc['control_guidance'])}. The adapters loaded with every control off give the same "
            f"hands as no adapter at all (largest difference {doc['off_max_abs_difference']:.1e}). FID is against "
            "the test split, the data's own distribution, which a control moves away from on purpose when it asks "
            "for hands the data rarely shows; *matched FID* is against the real training windows of the kind the "
            f"run asks for (calibrated fist tightness in the band shown, and where the request names a gesture, "
            f"windows the generator recorded with it; from {REFERENCE_WINDOWS} sampled windows; "
            "all of them for runs without control); its ratio is to the prior's FID against as many reference "
            "windows of any kind (a small reference inflates FID). A request naming a gesture also runs on the "
            "test bodies the generator gave that gesture (the data has such hands only on such bodies: its waves "
            "are raised arms); there every ratio is to the prior's hands on the same bodies, against the same "
            "real windows. Within 10%: matched FID and jerk at most 10% above the prior's.",
            "",
            "| Run | " + " | ".join(c[1] for c in cols) + " | matched FID ↓ (band, windows) | FID / prior | "
            "matched FID / prior | jerk / prior | within 10% |",
            "|---|" + "---:|" * (len(cols) + 4) + "---|",
        ]
        for label, m in q.items():
            lo, hi = m["matched_band"]
            kind = ", ".join([f"{lo:g}-{hi:g}", *m.get("matched_gestures", [])])
            lines.append(f"| {label} | " + " | ".join(report.fmt(m.get(k), f) for k, _, f in cols)
                         + f" | {_f(m['fid_matched'], '{:.3f}')} ({kind}, {m['matched_windows']}) | "
                         f"{_f(m.get('fid_vs_prior'))} | {_f(m.get('fid_matched_vs_prior'))} | "
                         f"{_f(m.get('jerk_vs_prior'))} | " + _verdict(m["within_10pct"]) + " |")
        lines.append("")
        for label, m in q.items():
            if "fid_band_only" in m:
                lines.append(f"- {label}: against the band alone (any gesture, {m['band_only_windows']} windows) "
                             f"its FID is {_f(m['fid_band_only'], '{:.3f}')}.")
        lines.append("")
    return "\n".join(lines)

