"""χ² goodness of fit of sample_bsdf against pdf_bsdf (equal-area and lobe-local bins)."""

import numpy as np
from scipy import stats

import usdsmits as us
from usdsmits.model.lobes import LobeSet

N_THETA = 40
N_PHI = 80
SUB = 8
REFINE = 48


def _refined_mass(lobes, wo, a, b, n_theta, n_phi):
    z0 = -1 + 2 * a / n_theta
    p0 = 2 * np.pi * b / n_phi
    cz = z0 + (2 / n_theta) * (np.arange(REFINE * 4) + 0.5) / (REFINE * 4)
    ph = p0 + (2 * np.pi / n_phi) * (np.arange(REFINE * 4) + 0.5) / (REFINE * 4)
    C, P = np.meshgrid(cz, ph, indexing="ij")
    S = np.sqrt(np.maximum(0, 1 - C * C))
    W = np.stack([S * np.cos(P), S * np.sin(P), C], -1).reshape(-1, 3)
    pdf = us.pdf_bsdf(lobes, np.broadcast_to(wo, W.shape), W).astype(np.float64)
    return pdf.sum() * (2 / n_theta) * (2 * np.pi / n_phi) / (REFINE * 4) ** 2


def _sphere_bins(w, n_theta=N_THETA, n_phi=N_PHI):
    it = np.clip(((w[:, 2] + 1) / 2 * n_theta).astype(int), 0, n_theta - 1)
    ip = np.clip(((np.arctan2(w[:, 1], w[:, 0]) % (2 * np.pi)) / (2 * np.pi) * n_phi).astype(int), 0, n_phi - 1)
    return it * n_phi + ip


def _local_frame(d):
    a = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    t = a - np.dot(a, d) * d
    t /= np.linalg.norm(t)
    return t, np.cross(d, t)


def local_cap_test(lobes, wo, center, cone_deg, samples_wi, n_r=12, n_phi=16, radius=6.0):
    """Bins local to a narrow lobe out to ``radius`` cones, plus one outside bin.

    Ring edges are uniform in v = √((1 − cos α)/(1 − cos α_max)), so the rings
    (and their integration sub-grids) are finest at the lobe's peak.
    """
    d = np.asarray(center, dtype=np.float64)
    d /= np.linalg.norm(d)
    t, b = _local_frame(d)
    cmax = 1 - np.cos(np.radians(min(radius * cone_deg, 60.0)))
    s = 1 - samples_wi @ d
    inside = s < cmax
    ir = np.clip((np.sqrt(np.clip(s, 0, None) / cmax) * n_r).astype(int), 0, n_r - 1)
    ph = np.arctan2(samples_wi @ b, samples_wi @ t) % (2 * np.pi)
    ip = np.clip((ph / (2 * np.pi) * n_phi).astype(int), 0, n_phi - 1)
    idx = np.where(inside, ir * n_phi + ip, n_r * n_phi)
    observed = np.bincount(idx, minlength=n_r * n_phi + 1).astype(np.float64)
    sub_r, sub_p = 64, 24
    v = (np.arange(n_r * sub_r) + 0.5) / (n_r * sub_r)
    ss = cmax * v * v
    ds = 2 * cmax * v / (n_r * sub_r)
    pp = 2 * np.pi * (np.arange(n_phi * sub_p) + 0.5) / (n_phi * sub_p)
    S, PH = np.meshgrid(ss, pp, indexing="ij")
    c = 1 - S
    sn = np.sqrt(np.maximum(0, 1 - c * c))
    W = (sn * np.cos(PH))[..., None] * t + (sn * np.sin(PH))[..., None] * b + c[..., None] * d
    W = W.reshape(-1, 3)
    pdf = us.pdf_bsdf(lobes, np.broadcast_to(wo, W.shape), W).astype(np.float64)
    pdf = pdf.reshape(n_r * sub_r, n_phi * sub_p) * ds[:, None] * (2 * np.pi / (n_phi * sub_p))
    m = pdf.reshape(n_r, sub_r, n_phi, sub_p).sum(axis=(1, 3)).ravel()
    expected_mass = np.append(m, max(0.0, 1.0 - m.sum()))
    return observed, expected_mass


def chi2_pvalue(observed, expected_mass, n):
    """p-value of the χ² statistic, cells with expectation < 5 pooled."""
    expected = expected_mass * n
    low = expected < 5
    obs = np.append(observed[~low], observed[low].sum())
    exp = np.append(expected[~low], expected[low].sum())
    keep = exp > 0
    obs, exp = obs[keep], exp[keep]
    # samples the pdf says are impossible fail the test outright
    if observed[expected_mass <= 0].sum() > 0 and np.any(observed[expected_mass <= 0] > 0):
        return 0.0
    exp = exp * (obs.sum() / exp.sum())  # the pdf's mass on the sphere is tested separately
    stat = ((obs - exp) ** 2 / exp).sum()
    return float(stats.chi2.sf(stat, len(obs) - 1))


def _sphere_masses(lobes, wo, singular):
    cz = -1 + 2 * (np.arange(N_THETA * SUB) + 0.5) / (N_THETA * SUB)
    ph = 2 * np.pi * (np.arange(N_PHI * SUB) + 0.5) / (N_PHI * SUB)
    C, P = np.meshgrid(cz, ph, indexing="ij")
    S = np.sqrt(1 - C * C)
    W = np.stack([S * np.cos(P), S * np.sin(P), C], -1).reshape(-1, 3)
    pdf = us.pdf_bsdf(lobes, np.broadcast_to(wo, W.shape), W).astype(np.float64)
    cell = (2.0 / (N_THETA * SUB)) * (2 * np.pi / (N_PHI * SUB))
    masses = pdf.reshape(N_THETA, SUB, N_PHI, SUB).sum(axis=(1, 3)) * cell
    for sx, sy, sz in singular:  # refine the bins around the integrable peak
        it = min(int((sz + 1) / 2 * N_THETA), N_THETA - 1)
        ip = int((np.arctan2(sy, sx) % (2 * np.pi)) / (2 * np.pi) * N_PHI) % N_PHI
        for dt in (-1, 0, 1):
            for dp in (-1, 0, 1):
                a, b = it + dt, (ip + dp) % N_PHI
                if 0 <= a < N_THETA:
                    masses[a, b] = _refined_mass(lobes, wo, a, b, N_THETA, N_PHI)
    return masses.ravel()


def goodness_of_fit(lobes_pdf, lobes_sample, wo, n, seed, caps=()):
    """p-values of the χ² tests for one view, and the pdf's total mass.

    ``caps`` lists narrow lobes as (lobe id, center, cone°). Samples carry the
    id of the lobe that drew them; samples of a narrow lobe must follow that
    lobe's own pdf (bins local to the lobe), the others the pdf of the
    remaining lobes (equal-area sphere bins), and the share of each narrow
    lobe's samples must match its mixture weight (binomial test). Together
    these pin down the whole distribution of ``sample_bsdf``.
    """
    rng = np.random.default_rng(seed)
    u = rng.random((n, 3))
    s = us.sample_bsdf(lobes_sample, np.broadcast_to(wo, (n, 3)), u)
    good = s.pdf > 0
    wi = s.wi[good].astype(np.float64)
    ids = s.lobe[good]
    singular = [np.array([-wo[0], -wo[1], wo[2]])]
    narrow = [c[0] for c in caps]
    pvalues = []
    total_mass = 0.0
    face = 0 if float(np.dot(lobes_pdf.face_normal[0], wo)) >= 0 else 10
    rest_ids = [k for k in lobes_pdf.lobes if k not in narrow and face <= k < face + 10]
    rest_share = 1.0
    for lobe_id, center, cone in caps:
        one = LobeSet({lobe_id: lobes_pdf.lobes[lobe_id]}, lobes_pdf.face_normal, dtype=lobes_pdf.dtype)
        rest = LobeSet({k: lobes_pdf.lobes[k] for k in lobes_pdf.lobes if k != lobe_id},
                       lobes_pdf.face_normal, dtype=lobes_pdf.dtype)
        c = np.asarray(center, float)[None] / np.linalg.norm(center)
        p_all = float(us.pdf_bsdf(lobes_pdf, wo, c)[0])
        p_one = float(us.pdf_bsdf(one, wo, c)[0])
        p_rest = float(us.pdf_bsdf(rest, wo, c)[0]) if rest.lobes else 0.0
        share = (p_all - p_rest) / (p_one - p_rest)
        mine = ids == lobe_id
        pvalues.append(float(stats.binomtest(int(mine.sum()), len(ids), min(max(share, 0.0), 1.0)).pvalue))
        obs_local, exp_local = local_cap_test(one, wo, center, cone, wi[mine])
        pvalues.append(chi2_pvalue(obs_local, exp_local, int(mine.sum())))
        total_mass += share * exp_local[:-1].sum()
        rest_share -= share
    if rest_ids:
        rest = LobeSet({k: lobes_pdf.lobes[k] for k in rest_ids}, lobes_pdf.face_normal, dtype=lobes_pdf.dtype)
        masses = _sphere_masses(rest, wo, singular)
        others = ~np.isin(ids, narrow)
        observed = np.bincount(_sphere_bins(wi[others]), minlength=masses.size).astype(np.float64)
        pvalues.insert(0, chi2_pvalue(observed, masses / max(masses.sum(), 1e-300), int(others.sum())))
        total_mass += rest_share * masses.sum()
    return pvalues, total_mass
