"""Evaluator throughput: one JSON line per figure.

Figures (N = 10⁶ directions, float32, medians of repeated runs):
- eval (and eval with the pdf), and sample, millions per second, through the
  public API and through the kernels, one and two threads, for a lobe set shared
  by the batch (one material: the float32 fused path) and for a lobe set per
  point (textured);
- the same lobes written in plain numpy, measured in the same run (peer);
- Mitsuba 3's ``principled`` BSDF eval on the same number of directions, when
  ``mitsuba`` is importable (peer; its ``llvm_ad_rgb`` variant needs a recent
  libLLVM: ``apt-get install libllvm19``, found automatically or through
  ``DRJIT_LIBLLVM_PATH``). It runs in a subprocess, so a crash of drjit's
  backend is reported as a line, not fatal.

Run: ``python bench/evaluator.py [--n 1000000] [--repeat 7] [--cpu-clock]``. ``--cpu-clock`` times the
numba figures in process CPU seconds instead of wall seconds (a loaded shared machine: wall time counts the
waits; at two threads CPU time counts both threads, so those figures are per CPU second, not per second).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import usdsmits as us  # noqa: E402
from _timing import median_time  # noqa: E402
from usdsmits.model import kernels  # noqa: E402

MATERIAL = dict(color=(0.95, 0.64, 0.54), roughness=0.3, metallic=0.7)


def emit(**record):
    print(json.dumps(record), flush=True)


def directions(rng, n):
    v = rng.normal(size=(n, 3)).astype(np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])
    return v


def numpy_eval(params, wo, wi):
    """The single-layer reflected lobes in plain numpy (same formulas, same tables)."""
    lobes = us.lobes_from_params(params, dtype=np.float32)
    from usdsmits.model import layout as L
    from usdsmits.model.tables import highlight_tables
    tab = highlight_tables()
    n = np.array([0, 0, 1.0], np.float32)
    mo = wo[:, 2]
    mi = wi[:, 2]
    ok = (mo > 0) & (mi > 0)
    out = np.zeros_like(wo)
    d = lobes.lobes.get(L.DIFFUSE)
    if d is not None:
        g = (1 - (1 - mo) ** 5) * (1 - (1 - mi) ** 5)
        out += (d.cperp[0] * g[:, None] + d.cpar[0]) * (mi / np.pi)[:, None]
    h = wo + wi
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    hwo = np.sum(h * wo, axis=1)
    f5 = (1 - hwo) ** 5
    xi = np.sqrt(np.clip(mi, 0, 1)) * (tab.n_x - 1)
    xo = np.sqrt(np.clip(mo, 0, 1)) * (tab.n_x - 1)
    for slot in (L.SPECULAR[0], L.REFLECTION[0]):
        lobe = lobes.lobes.get(slot)
        if lobe is None:
            continue
        p = float(lobe.p_t[0])
        row = np.array([np.interp((math.log(p) - tab.log_p_min) / tab.log_p_step, np.arange(tab.n_p), tab.norm[:, k])
                        for k in range(tab.n_x)], np.float32)
        nn = np.interp(xi, np.arange(tab.n_x), row) * np.interp(xo, np.arange(tab.n_x), row)
        D = p * np.exp(-p * (1 - h[:, 2] ** 2)) / (np.pi * (1 - math.exp(-p)))
        G = D / (4 * (mi + mo - mi * mo))
        F = lobe.cperp[0] + (lobe.cpar[0] - lobe.cperp[0]) * f5[:, None]
        out += F * (G * nn * mi)[:, None]
    out[~ok] = 0
    return out


def bench_mitsuba(n, wo, wi, repeat):
    try:
        import mitsuba as mi
    except ImportError:
        emit(figure="mitsuba_principled_eval", available=False, reason="mitsuba is not installed")
        return None
    variant = next((v for v in ("llvm_ad_rgb", "llvm_rgb") if v in mi.variants()), None)
    if variant is None:
        emit(figure="mitsuba_principled_eval", available=False, reason="no vectorized (llvm) variant")
        return None
    try:
        mi.set_variant(variant)
    except Exception as exc:  # libLLVM missing: say so rather than fail the bench
        emit(figure="mitsuba_principled_eval", available=False, reason=f"{variant}: {exc}".splitlines()[0])
        return None
    import drjit as dr
    bsdf = mi.load_dict({"type": "principled", "base_color": {"type": "rgb", "value": list(MATERIAL["color"])},
                         "roughness": MATERIAL["roughness"], "metallic": MATERIAL["metallic"]})
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(wo[:, 0], wo[:, 1], wo[:, 2])
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    ctx = mi.BSDFContext()
    dwi = mi.Vector3f(wi[:, 0], wi[:, 1], wi[:, 2])

    def run():
        value = bsdf.eval(ctx, si, dwi)
        dr.eval(value)
        dr.sync_thread()
    seconds = median_time(run, repeat)
    emit(figure="mitsuba_principled_eval", variant=variant, n=n, mevals_per_s=n / seconds / 1e6,
         threads=os.cpu_count())
    return n / seconds / 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--cpu-clock", action="store_true", help="time in process CPU seconds, not wall seconds")
    ap.add_argument("--mitsuba-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    clock = time.process_time if args.cpu_clock else time.perf_counter
    clock_name = "process_cpu" if args.cpu_clock else "wall"
    n = args.n
    rng = np.random.default_rng(0)
    wo = directions(rng, n)
    wi = directions(rng, n)
    u = rng.random((n, 3)).astype(np.float32)
    params = us.SmitsParams(**MATERIAL)
    shared = us.lobes_from_params(params)
    per_point = us.lobes_from_params(us.SmitsParams(**{**MATERIAL, "color": np.tile(MATERIAL["color"], (n, 1))}))
    soa_o = [np.ascontiguousarray(wo[:, k]) for k in range(3)]
    soa_i = [np.ascontiguousarray(wi[:, k]) for k in range(3)]
    soa_u = [np.ascontiguousarray(u[:, k]) for k in range(3)]
    out = np.empty((4, n), np.float32)
    samp = [np.empty(n, np.float32) for _ in range(7)] + [np.empty(n, np.int32)]

    for threads in (() if args.mitsuba_child else (1, 2)):
        if threads > numba.config.NUMBA_NUM_THREADS:
            continue
        numba.set_num_threads(threads)
        for name, lobes in (("shared", shared), ("per_point", per_point)):
            args_k = lobes.kernel_args()

            def timed(fn, figure, level, key="mevals_per_s"):
                t = median_time(fn, args.repeat, clock)
                emit(figure=figure, level=level, lobes=name, threads=threads, n=n, clock=clock_name,
                     **{key: n / t / 1e6})
            timed(lambda: kernels.eval_pdf_chunked(*args_k, *soa_o, *soa_i, out[0], out[1], out[2], out[3], False),
                  "eval", "kernel")
            timed(lambda: kernels.eval_pdf_chunked(*args_k, *soa_o, *soa_i, out[0], out[1], out[2], out[3], True),
                  "eval_pdf", "kernel")
            timed(lambda: kernels.eval_pdf_points(*args_k, *soa_o, *soa_i, out[0], out[1], out[2], out[3], False),
                  "eval", "kernel_per_point_loop")
            timed(lambda: us.eval_bsdf(lobes, wo, wi), "eval", "api")
            timed(lambda: kernels.sample_points(*args_k, *soa_o, *soa_u, *samp), "sample", "kernel", "msamples_per_s")
            timed(lambda: us.sample_bsdf(lobes, wo, u), "sample", "api", "msamples_per_s")
    if not args.mitsuba_child:
        t = median_time(lambda: numpy_eval(params, wo, wi), max(3, args.repeat // 2))
        emit(figure="numpy_eval_peer", n=n, mevals_per_s=n / t / 1e6)
    if args.mitsuba_child:
        bench_mitsuba(n, wo, wi, args.repeat)
        return
    import glob
    import subprocess
    env = dict(os.environ)
    if "DRJIT_LIBLLVM_PATH" not in env:
        # drjit's LLVM backend wants a recent libLLVM (Debian: apt-get install libllvm19)
        found = sorted(glob.glob("/usr/lib/*/libLLVM.so.19*") + glob.glob("/usr/lib/*/libLLVM-19*.so*"))
        if found:
            env["DRJIT_LIBLLVM_PATH"] = found[0]
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--n", str(n), "--repeat", str(args.repeat),
                           "--mitsuba-child"], capture_output=True, text=True, env=env)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("{") and "mitsuba" in l]
    if lines:
        print(lines[-1], flush=True)
    else:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1][:200]
        emit(figure="mitsuba_principled_eval", available=False, reason=f"peer crashed (exit {proc.returncode}): {tail}")


if __name__ == "__main__":
    main()
