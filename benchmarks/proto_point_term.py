"""Could a hand-written kernel beat inductor on the ICP step's point term?  A measurement, not product code.

The point term on the hot path's shapes (256 points, 48 spheres, 32 particles, one thread): nearest sphere,
residual and its derivative along a tangent, as (a) inductor compiles ``point_residuals_t`` + jvp, (b) one
C++ loop nest (dense, vectorised by GCC), (c) the same pruned by the previous step's correspondence (exact:
a sphere can only win where r_k - best < d < r_k + best, tested on d^2 first), (d) pruned by bounding spheres
of the hand's parts (five fingers, the palm in four: a part is skipped when, for every particle, the point is
farther from the part's bounding sphere than its best so far).  On a real frame: the 256 points observe()
samples and 32 particles drawn as the tracker draws them.  Builds a throwaway
extension with ``torch.utils.cpp_extension.load_inline`` (~30 s, needs ninja and a C++ compiler).

    python benchmarks/proto_point_term.py

What it shows: the dense C++ loop is about as square-root-bound as inductor's (~20% faster on the point
term, not worth an extension to build and ship), and both exact prunings cost more than they save, since
the 32 particles of a frame differ enough that some particle always needs the pair.
"""
import os, statistics, tempfile, time

import torch

SRC = r"""
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

// Layouts as on the hot path: points P (3, S), centres C and tangents T (3, K, N), radii R (K); particles
// innermost, so every loop over n is one vectorised pass.  best/bk: each particle's best surface distance
// and sphere so far; ties go to the lower sphere index.
static inline void scan_sphere(int k, float rk, const float* cx, const float* cy, const float* cz, float px, float py,
                               float pz, int N, float* best, int* bk) {
  #pragma GCC ivdep
  for (int n = 0; n < N; ++n) {
    float dx = px - cx[n], dy = py - cy[n], dz = pz - cz[n];
    float e = std::fabs(std::sqrt(dx * dx + dy * dy + dz * dz) - rk);
    bool lt = (e < best[n]) | ((e == best[n]) & (k < bk[n]));
    best[n] = lt ? e : best[n];
    bk[n] = lt ? k : bk[n];
  }
}

// residual |d - r| of point s at each particle's chosen sphere and its derivative along the tangent
static inline void finish_row(int s, int N, int KN, float px, float py, float pz, const float* c, const float* t,
                              const float* rad, const int* bk, float* ro, float* jo, int* io) {
  #pragma GCC ivdep
  for (int n = 0; n < N; ++n) {
    const int o = bk[n] * N + n;
    float dx = c[o] - px, dy = c[KN + o] - py, dz = c[2 * KN + o] - pz;
    float d = std::sqrt(std::max(dx * dx + dy * dy + dz * dz, 1e-12f));
    float e = d - rad[bk[n]];
    float sg = e > 0.f ? 1.f : (e < 0.f ? -1.f : 0.f);
    ro[s * N + n] = std::fabs(e);
    jo[s * N + n] = sg * (dx * t[o] + dy * t[KN + o] + dz * t[2 * KN + o]) / d;
    io[s * N + n] = bk[n];
  }
}

struct Out {
  torch::Tensor r, J, idx;
  float *ro, *jo;
  int* io;
  Out(int S, int N, const torch::Tensor& like)
      : r(torch::empty({S, N}, like.options())), J(torch::empty({S, N}, like.options())),
        idx(torch::empty({S, N}, torch::dtype(torch::kInt32))), ro(r.data_ptr<float>()), jo(J.data_ptr<float>()),
        io(idx.data_ptr<int>()) {}
};

// (b) dense: every sphere for every point
std::vector<torch::Tensor> point_term(torch::Tensor P, torch::Tensor C, torch::Tensor T, torch::Tensor R) {
  const int S = P.size(1), K = C.size(1), N = C.size(2), KN = K * N;
  const float *p = P.data_ptr<float>(), *c = C.data_ptr<float>(), *t = T.data_ptr<float>(), *rad = R.data_ptr<float>();
  Out out(S, N, C);
  alignas(64) float best[64];
  alignas(64) int bk[64];
  for (int s = 0; s < S; ++s) {
    const float px = p[s], py = p[S + s], pz = p[2 * S + s];
    std::fill(best, best + N, std::numeric_limits<float>::infinity());
    std::fill(bk, bk + N, 0);
    for (int k = 0; k < K; ++k) scan_sphere(k, rad[k], c + k * N, c + KN + k * N, c + 2 * KN + k * N, px, py, pz, N, best, bk);
    finish_row(s, N, KN, px, py, pz, c, t, rad, bk, out.ro, out.jo, out.io);
  }
  return {out.r, out.J, out.idx};
}

// (c) pruned by the previous correspondence: start from its distance; a sphere can only win where
// rk - best < d < rk + best, tested on d^2 for every particle before any square root
std::vector<torch::Tensor> point_term_pruned(torch::Tensor P, torch::Tensor C, torch::Tensor T, torch::Tensor R,
                                             torch::Tensor prev) {
  const int S = P.size(1), K = C.size(1), N = C.size(2), KN = K * N;
  const float *p = P.data_ptr<float>(), *c = C.data_ptr<float>(), *t = T.data_ptr<float>(), *rad = R.data_ptr<float>();
  const int* pv = prev.data_ptr<int>();
  Out out(S, N, C);
  alignas(64) float best[64];
  alignas(64) int bk[64];
  for (int s = 0; s < S; ++s) {
    const float px = p[s], py = p[S + s], pz = p[2 * S + s];
    float bmax = 0.f;
    for (int n = 0; n < N; ++n) {
      const int k = pv[s * N + n], o = k * N + n;
      float dx = px - c[o], dy = py - c[KN + o], dz = pz - c[2 * KN + o];
      best[n] = std::fabs(std::sqrt(dx * dx + dy * dy + dz * dz) - rad[k]);
      bk[n] = k;
      bmax = std::max(bmax, best[n]);
    }
    for (int k = 0; k < K; ++k) {
      const float rk = rad[k];
      const float *cx = c + k * N, *cy = c + KN + k * N, *cz = c + 2 * KN + k * N;
      const float lo = std::max(rk - bmax, 0.f), hi = rk + bmax, lo2 = lo * lo, hi2 = hi * hi;
      bool any = false;
      #pragma GCC ivdep
      for (int n = 0; n < N; ++n) {
        float dx = px - cx[n], dy = py - cy[n], dz = pz - cz[n];
        float d2 = dx * dx + dy * dy + dz * dz;
        any |= (d2 > lo2) & (d2 < hi2);
      }
      if (any) scan_sphere(k, rk, cx, cy, cz, px, py, pz, N, best, bk);
    }
    finish_row(s, N, KN, px, py, pz, c, t, rad, bk, out.ro, out.jo, out.io);
  }
  return {out.r, out.J, out.idx};
}

// (d) pruned by bounding spheres of the hand's parts: perm lists the spheres part by part, gstart (G + 1)
// where each part starts; a part is skipped when every particle's point is farther from its bound than its
// best so far (outside the bound, every member's surface is at least that far)
std::vector<torch::Tensor> point_term_groups(torch::Tensor P, torch::Tensor C, torch::Tensor T, torch::Tensor R,
                                             torch::Tensor perm_t, torch::Tensor gstart_t) {
  const int S = P.size(1), K = C.size(1), N = C.size(2), KN = K * N, G = gstart_t.size(0) - 1;
  const float *p = P.data_ptr<float>(), *c = C.data_ptr<float>(), *t = T.data_ptr<float>(), *rad = R.data_ptr<float>();
  const int *perm = perm_t.data_ptr<int>(), *gs = gstart_t.data_ptr<int>();
  Out out(S, N, C);
  std::vector<float> gc(3 * G * N), gr(G * N);
  for (int g = 0; g < G; ++g) {
    const int m = gs[g + 1] - gs[g];
    for (int n = 0; n < N; ++n) {
      float sx = 0, sy = 0, sz = 0;
      for (int q = gs[g]; q < gs[g + 1]; ++q) {
        const int o = perm[q] * N + n;
        sx += c[o]; sy += c[KN + o]; sz += c[2 * KN + o];
      }
      sx /= m; sy /= m; sz /= m;
      float rr = 0;
      for (int q = gs[g]; q < gs[g + 1]; ++q) {
        const int o = perm[q] * N + n;
        float dx = c[o] - sx, dy = c[KN + o] - sy, dz = c[2 * KN + o] - sz;
        rr = std::max(rr, std::sqrt(dx * dx + dy * dy + dz * dz) + rad[perm[q]]);
      }
      gc[g * N + n] = sx; gc[(G + g) * N + n] = sy; gc[(2 * G + g) * N + n] = sz;
      gr[g * N + n] = rr * 1.0001f + 1e-4f;  // a little slack: the bound must not cut by rounding
    }
  }
  alignas(64) float best[64];
  alignas(64) int bk[64];
  std::vector<float> lb(G * N), lbmin(G);
  std::vector<int> order(G);
  long evaluated = 0;
  for (int s = 0; s < S; ++s) {
    const float px = p[s], py = p[S + s], pz = p[2 * S + s];
    std::fill(best, best + N, std::numeric_limits<float>::infinity());
    std::fill(bk, bk + N, 0);
    for (int g = 0; g < G; ++g) {
      float mn = std::numeric_limits<float>::infinity();
      for (int n = 0; n < N; ++n) {
        float dx = px - gc[g * N + n], dy = py - gc[(G + g) * N + n], dz = pz - gc[(2 * G + g) * N + n];
        lb[g * N + n] = std::sqrt(dx * dx + dy * dy + dz * dz) - gr[g * N + n];
        mn = std::min(mn, lb[g * N + n]);
      }
      lbmin[g] = mn;
      order[g] = g;
    }
    std::sort(order.begin(), order.end(), [&](int a, int b) { return lbmin[a] < lbmin[b]; });
    for (int g : order) {
      bool need = false;
      for (int n = 0; n < N; ++n) need |= lb[g * N + n] < best[n];
      if (!need) continue;
      for (int q = gs[g]; q < gs[g + 1]; ++q) {
        const int k = perm[q];
        scan_sphere(k, rad[k], c + k * N, c + KN + k * N, c + 2 * KN + k * N, px, py, pz, N, best, bk);
        evaluated += N;
      }
    }
    finish_row(s, N, KN, px, py, pz, c, t, rad, bk, out.ro, out.jo, out.io);
  }
  auto frac = torch::full({1}, (float)evaluated / ((float)S * K * N));
  return {out.r, out.J, out.idx, frac};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("point_term", &point_term);
  m.def("point_term_pruned", &point_term_pruned);
  m.def("point_term_groups", &point_term_groups);
}
"""


def _median_us(f, n: int = 500) -> float:
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(ts)


def main() -> int:
    from torch.utils.cpp_extension import load_inline

    from torchhand.bench import _rendered_frame
    from torchhand.cost import nearest_sphere_t, point_residuals_t

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ext = load_inline("torchhand_point_term_proto", cpp_sources=SRC,
                      extra_cflags=["-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math"],
                      build_directory=tempfile.mkdtemp(prefix="torchhand_proto_"), verbose=False)
    build = time.perf_counter() - t0
    S, K, N = 256, 48, 32
    g = torch.Generator().manual_seed(0)
    model, obs, parts = _rendered_frame(40, N)
    pts = obs.sampled.float().T.contiguous()
    cen = model.forward_channels(parts.T.contiguous())[0].contiguous()
    tan = (torch.randn(3, K, N, generator=g) * 20).contiguous()
    rad = model.radii.float().contiguous()
    # the previous step's correspondences: the nearest spheres of slightly moved centres
    prev = nearest_sphere_t(pts, (cen + torch.randn(3, K, N, generator=g) * 0.5), rad).int().contiguous()
    truth = nearest_sphere_t(pts, cen, rad).int()
    # parts: the five fingers, the palm split in four by the spheres' x at rest
    grp = model.fk_constants().part[:K].clone()
    palm = (grp == 5).nonzero().flatten()
    rest_x = model.forward_channels(torch.zeros(26, 1))[0][0, palm, 0]
    for i, chunk in enumerate(rest_x.argsort().tensor_split(4)):
        grp[palm[chunk]] = 5 + i
    perm = grp.argsort(stable=True).int().contiguous()
    gstart = torch.cat([torch.zeros(1, dtype=torch.long), torch.bincount(grp).cumsum(0)]).int().contiguous()

    def torch_term(P, C, T, R):
        return torch.func.jvp(lambda c: point_residuals_t(P, c, R), (C,), (T,))
    opts = {"cpp_wrapper": True, "assert_indirect_indexing": False, "cpp.min_chunk_size": 65536}
    tc = torch.compile(torch_term, dynamic=False, fullgraph=True, options=opts)
    r0, j0 = tc(pts, cen, tan, rad)
    r1, _, _ = ext.point_term(pts, cen, tan, rad)
    r2, _, i2 = ext.point_term_pruned(pts, cen, tan, rad, prev)
    r3, _, i3, frac = ext.point_term_groups(pts, cen, tan, rad, perm, gstart)
    empty = torch.compile(lambda p, c, t, r: (p.sum() + c.sum(), t.sum() + r.sum()), dynamic=False, fullgraph=True,
                          options=opts)
    empty(pts, cen, tan, rad)
    rows = {"inductor: point_residuals_t + jvp, compiled": lambda: tc(pts, cen, tan, rad),
            "C++, dense": lambda: ext.point_term(pts, cen, tan, rad),
            "C++, pruned by the previous correspondence": lambda: ext.point_term_pruned(pts, cen, tan, rad, prev),
            "C++, pruned by the parts' bounding spheres": lambda: ext.point_term_groups(pts, cen, tan, rad, perm, gstart),
            "(a near-empty compiled call with the same inputs)": lambda: empty(pts, cen, tan, rad)}
    times = {k: min(_median_us(f) for _ in range(2)) for k, f in rows.items()}
    print(f"proto_point_term: {os.cpu_count()} cores, torch {torch.__version__}, 1 thread, {S} points x {K} spheres x "
          f"{N} particles; extension built in {build:.0f} s; load average {os.getloadavg()[0]:.1f}")
    print("| point term | us per call |\n|---|---|")
    for k, v in times.items():
        print(f"| {k} | {v:.1f} |")
    print(f"residuals agree with inductor's to {float((r1 - r0).abs().max()):.1e} mm (dense), "
          f"{float((r2 - r0).abs().max()):.1e} mm (pruned); pruned picks the table's sphere in "
          f"{100 * float((i2 == truth).float().mean()):.2f}% of pairs; the previous correspondence differs in "
          f"{100 * float((prev != truth).float().mean()):.1f}%; the parts' bounds pick it in "
          f"{100 * float((i3 == truth).float().mean()):.2f}% and still evaluate {100 * float(frac):.0f}% of the pairs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
