// libhairlook_order: the SAH count-median BVH input order of service/hairlook/bvh_order.py, natively.
//
// lavapipe builds its BVH by splitting the input index range [first, last] in the middle (the left child takes
// ceil(n / 2) items), so the input order is the tree. This orders boxes so that tree is a count-balanced binary
// tree with SAH-chosen axes: every range is split into its ceil(n / 2) boxes of smallest centroid along one axis
// and the rest, the axis minimising SA(left) n_left + SA(right) n_right (first axis on equal cost).
//
// It returns exactly the permutation of sah_median_order_numpy (the reference, level by level with numpy):
// * per axis a list of the box ids sorted by centroid lo + hi (float64), stable (ties by id, NaN last), kept
//   sorted inside every range by stable partitions, so a list's order is always (centroid, id) order;
// * float64 costs evaluated in numpy's order: e = max(max(hi) - min(lo), 0); area = e0 e1 + e1 e2 + e2 e0;
//   cost = area_l n_l + area_r n_r (compiled with -ffp-contract=off: no fused multiply-add); numpy's argmin (the
//   first minimum; the first NaN if any). Bounds are exact minima and maxima, so their evaluation order is free.
//
// Ranges are independent, so the order of the work is free too:
// * large ranges (more than kLocalMax boxes) breadth first, in passes that read the boxes in id order: each id
//   keeps its range and, per axis, which half of its range's list it is in (bits of one byte), so a level is one
//   sequential pass over the boxes (half bounds, then the chosen side) and one pass over each list (the stable
//   partition, which also records the halves for the next level) instead of a random box read per list entry;
// * then every range of at most kLocalMax boxes as a compact problem (boxes copied in list-0 order, ids replaced
//   by local indices: a bijection, so every list order and decision is unchanged) that stays in the core's
//   cache, depth first;
// * with threads = 2, the passes are split between two threads by ids or by ranges (disjoint writes).
// Inputs: lo, hi row-major n x 3 float64 without NaN (the Python wrapper checks). O(n log n).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <new>
#include <thread>
#include <vector>

namespace {

constexpr uint32_t kLocalMax = 1u << 13;      // 8 k boxes: 400 kB of boxes and lists, in a core's L2
constexpr uint32_t kParallelMin = 1u << 15;   // below this one thread does all
constexpr uint32_t kPrefetch = 64;            // list entries ahead

struct Box {
  double lo[3];
  double hi[3];
};

struct Bounds {
  double mn[3] = {std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity(),
                  std::numeric_limits<double>::infinity()};
  double mx[3] = {-std::numeric_limits<double>::infinity(), -std::numeric_limits<double>::infinity(),
                  -std::numeric_limits<double>::infinity()};
  void add(const double* lo, const double* hi) {
    for (int k = 0; k < 3; ++k) {
      mn[k] = lo[k] < mn[k] ? lo[k] : mn[k];
      mx[k] = hi[k] > mx[k] ? hi[k] : mx[k];
    }
  }
  void add(const Bounds& b) { add(b.mn, b.mx); }
  // SA / 2, as numpy computes it: e = np.maximum(mx - mn, 0) (a NaN stays NaN), e0 e1 + e1 e2 + e2 e0
  double half_area() const {
    double e[3];
    for (int k = 0; k < 3; ++k) {
      e[k] = mx[k] - mn[k];
      e[k] = e[k] < 0.0 ? 0.0 : e[k];
    }
    return e[0] * e[1] + e[1] * e[2] + e[2] * e[0];
  }
};

inline int argmin3(const double c[3]) {  // np.argmin: the first minimum; the first NaN if any
  if (std::isnan(c[0])) return 0;
  int best = 0;
  for (int a = 1; a < 3; ++a) {
    if (std::isnan(c[a])) return a;
    if (c[a] < c[best]) best = a;
  }
  return best;
}

inline uint32_t mid_of(uint32_t s, uint32_t e) { return s + (e - s + 1) / 2; }

// Runs f(0) and, with two threads, f(1) on a second thread.
template <class F>
void par2(int threads, F&& f) {
  if (threads < 2) {
    f(0);
    return;
  }
  std::thread t([&] { f(1); });
  f(0);
  t.join();
}

// ------------------------------------------------------------------------------------------ local problems
struct Local {  // one thread's compact problem, sized kLocalMax
  std::vector<Box> box;
  std::vector<uint32_t> ids, out, la[3], lb[3];
  std::vector<uint8_t> flag;
  void reserve(uint32_t m) {
    box.resize(m);
    ids.resize(m);
    out.resize(m);
    for (int a = 0; a < 3; ++a) {
      la[a].resize(m);
      lb[a].resize(m);
    }
    flag.resize(m);
  }
};

struct LocalWork {
  const Box* box;  // by local id
  uint8_t* flag;   // by local id: goes right in the current split
  uint32_t* out;   // by position: the final order (local ids)
};

inline double list_half_area(const Box* box, const uint32_t* L, uint32_t s, uint32_t e) {
  Bounds b;
  for (uint32_t i = s; i < e; ++i) b.add(box[L[i]].lo, box[L[i]].hi);
  return b.half_area();
}

void split(const LocalWork& w, uint32_t* const src[3], uint32_t* const dst[3], uint32_t s, uint32_t e) {
  const uint32_t n = e - s;
  if (n <= 2) {
    // two boxes: every axis costs area(a) + area(b) (the same sum in either order), so axis 0 wins: list 0 order
    w.out[s] = src[0][s];
    if (n == 2) w.out[s + 1] = src[0][s + 1];
    return;
  }
  const uint32_t m = mid_of(s, e);
  const double nl = double(m - s), nr = double(e - m);
  double cost[3];
  for (int a = 0; a < 3; ++a)
    cost[a] = list_half_area(w.box, src[a], s, m) * nl + list_half_area(w.box, src[a], m, e) * nr;
  const int axis = argmin3(cost);
  const uint32_t* S = src[axis];
  for (uint32_t i = s; i < m; ++i) w.flag[S[i]] = 0;
  for (uint32_t i = m; i < e; ++i) w.flag[S[i]] = 1;
  for (int a = 0; a < 3; ++a) {
    uint32_t* D = dst[a];
    if (a == axis) {
      std::memcpy(D + s, S + s, size_t(n) * sizeof(uint32_t));
      continue;
    }
    const uint32_t* L = src[a];
    uint32_t l = s, r = m;
    for (uint32_t i = s; i < e; ++i) {  // branch free: the side is a coin toss for the branch predictor
      const uint32_t id = L[i];
      const uint32_t f = w.flag[id];
      D[f ? r : l] = id;
      r += f;
      l += 1 - f;
    }
  }
  split(w, dst, src, s, m);
  split(w, dst, src, m, e);
}

// The range [s, e) of the global lists L as a compact problem; writes its order to out[s, e).
void solve_local(Local& lc, const double* lo, const double* hi, uint32_t* const L[3], uint32_t* loc, uint32_t s,
                 uint32_t e, uint32_t* out) {
  const uint32_t n = e - s;
  for (uint32_t j = 0; j < n; ++j) {
    if (j + kPrefetch < n) {  // random reads of the global arrays: a cache miss each
      const uint32_t ahead = L[0][s + j + kPrefetch];
      __builtin_prefetch(lo + 3 * size_t(ahead));
      __builtin_prefetch(hi + 3 * size_t(ahead));
      __builtin_prefetch(loc + ahead, 1);
    }
    const uint32_t id = L[0][s + j];
    lc.ids[j] = id;
    std::memcpy(lc.box[j].lo, lo + 3 * size_t(id), sizeof(lc.box[j].lo));
    std::memcpy(lc.box[j].hi, hi + 3 * size_t(id), sizeof(lc.box[j].hi));
    loc[id] = j;
    lc.la[0][j] = j;
  }
  for (int a = 1; a < 3; ++a)
    for (uint32_t j = 0; j < n; ++j) {
      if (j + kPrefetch < n) __builtin_prefetch(loc + L[a][s + j + kPrefetch]);
      lc.la[a][j] = loc[L[a][s + j]];
    }
  uint32_t* A[3] = {lc.la[0].data(), lc.la[1].data(), lc.la[2].data()};
  uint32_t* B[3] = {lc.lb[0].data(), lc.lb[1].data(), lc.lb[2].data()};
  const LocalWork lw{lc.box.data(), lc.flag.data(), lc.out.data()};
  split(lw, A, B, 0, n);
  for (uint32_t j = 0; j < n; ++j) out[s + j] = lc.ids[lc.out[j]];
}

// ------------------------------------------------------------------------------------------ sorting
// Stable LSD radix sort of the ids by centroid: the order of numpy's stable argsort (ties by id, NaN last).
struct KeyId {
  uint64_t k;
  uint32_t id;
};

inline uint64_t sort_key(double c) {
  if (std::isnan(c)) return ~uint64_t(0);
  if (c == 0.0) c = 0.0;  // -0 == +0: one key
  uint64_t u;
  std::memcpy(&u, &c, sizeof u);
  return (u >> 63) ? ~u : (u | (uint64_t(1) << 63));
}

constexpr int kDigitBits = 11, kDigits = 6, kBuckets = 1 << kDigitBits;

void sort_axis(const double* lo, const double* hi, uint32_t n, int a, KeyId* buf0, KeyId* buf1, uint32_t* list) {
  uint32_t hist[kDigits * kBuckets] = {};  // 48 kB on the stack: nothing on a thread allocates
  for (uint32_t i = 0; i < n; ++i) {
    const uint64_t k = sort_key(lo[3 * size_t(i) + a] + hi[3 * size_t(i) + a]);
    buf0[i] = KeyId{k, i};
    for (int d = 0; d < kDigits; ++d) ++hist[size_t(d) * kBuckets + ((k >> (d * kDigitBits)) & (kBuckets - 1))];
  }
  KeyId* src = buf0;
  KeyId* dst = buf1;
  for (int d = 0; d < kDigits; ++d) {
    uint32_t* h = hist + size_t(d) * kBuckets;
    const uint32_t first = uint32_t((src[0].k >> (d * kDigitBits)) & (kBuckets - 1));
    if (h[first] == n) continue;  // one digit value: the pass keeps the order
    uint32_t sum = 0;
    for (int b = 0; b < kBuckets; ++b) {
      const uint32_t c = h[b];
      h[b] = sum;
      sum += c;
    }
    for (uint32_t i = 0; i < n; ++i) dst[h[(src[i].k >> (d * kDigitBits)) & (kBuckets - 1)]++] = src[i];
    std::swap(src, dst);
  }
  for (uint32_t i = 0; i < n; ++i) list[i] = src[i].id;
}

// ------------------------------------------------------------------------------------------ the order
struct Range {
  uint32_t s, e;
};

int order(const double* lo, const double* hi, int64_t n64, int64_t* out, int threads) {
  if (n64 < 0 || n64 > int64_t(UINT32_MAX)) return 2;
  const uint32_t n = uint32_t(n64);
  if (n <= 2) {  // the reference returns the input order for n <= 2
    for (uint32_t i = 0; i < n; ++i) out[i] = i;
    return 0;
  }
  const int nt = (threads >= 2 && n >= kParallelMin) ? 2 : 1;
  std::vector<uint32_t> la[3], lb[3];
  for (int a = 0; a < 3; ++a) {
    la[a].resize(n);
    lb[a].resize(n);
  }
  {
    std::vector<KeyId> kb(size_t(2) * nt * n);  // allocated here: nothing on the threads allocates
    par2(nt, [&](int t) {
      KeyId* b0 = kb.data() + size_t(2 * t) * n;
      for (int a = 0; a < 3; ++a)
        if (nt == 1 || (a == 1) == (t == 1))  // two threads: axis 1 on the second, axes 0 and 2 on the first
          sort_axis(lo, hi, n, a, b0, b0 + n, la[a].data());
    });
  }
  uint32_t* L[3] = {la[0].data(), la[1].data(), la[2].data()};
  uint32_t* D[3] = {lb[0].data(), lb[1].data(), lb[2].data()};
  std::vector<uint32_t> out32(n), loc(n);
  std::vector<Range> rg{{0, n}};

  if (n > kLocalMax) {
    // Breadth-first levels while a range is large. hb[id]: bit a = id is in the right half of its range's list
    // a; bit 7 = goes right in the current split. rid[id] = its range's index in rg.
    std::vector<uint8_t> hb(n, 0);
    std::vector<uint32_t> rid(n, 0);
    const uint32_t m0 = mid_of(0, n);
    for (int a = 0; a < 3; ++a)
      for (uint32_t p = m0; p < n; ++p) hb[L[a][p]] |= uint8_t(1u << a);
    std::vector<Bounds> acc;
    std::vector<int> axis;
    std::vector<Range> next;
    for (;;) {
      uint32_t big = 0;
      for (const Range& r : rg) big = std::max(big, r.e - r.s);
      if (big <= kLocalMax) break;
      const size_t R = rg.size();
      // half bounds per (range, axis, side), each thread over half of the ids, in id order
      acc.assign(size_t(nt) * R * 6, Bounds());
      par2(nt, [&](int t) {
        Bounds* A = acc.data() + size_t(t) * R * 6;
        const uint32_t i0 = t == 0 ? 0 : n / 2, i1 = (nt == 1 || t == 1) ? n : n / 2;
        for (uint32_t i = i0; i < i1; ++i) {
          Bounds* ar = A + size_t(rid[i]) * 6;
          const uint8_t h = hb[i];
          const double* bl = lo + 3 * size_t(i);
          const double* bh = hi + 3 * size_t(i);
          ar[0 + (h & 1)].add(bl, bh);
          ar[2 + ((h >> 1) & 1)].add(bl, bh);
          ar[4 + ((h >> 2) & 1)].add(bl, bh);
        }
      });
      axis.assign(R, 0);
      for (size_t r = 0; r < R; ++r) {
        const uint32_t s = rg[r].s, e = rg[r].e, m = mid_of(s, e);
        const double nl = double(m - s), nr = double(e - m);
        double cost[3];
        for (int a = 0; a < 3; ++a) {
          Bounds bl = acc[r * 6 + 2 * a], br = acc[r * 6 + 2 * a + 1];
          for (int t = 1; t < nt; ++t) {
            bl.add(acc[(size_t(t) * R + r) * 6 + 2 * a]);
            br.add(acc[(size_t(t) * R + r) * 6 + 2 * a + 1]);
          }
          cost[a] = bl.half_area() * nl + br.half_area() * nr;
        }
        axis[r] = argmin3(cost);
      }
      // the chosen side of every id; its range in the next level is 2 rid + side
      par2(nt, [&](int t) {
        const uint32_t i0 = t == 0 ? 0 : n / 2, i1 = (nt == 1 || t == 1) ? n : n / 2;
        for (uint32_t i = i0; i < i1; ++i) {
          const uint32_t side = (hb[i] >> axis[rid[i]]) & 1u;
          hb[i] = uint8_t(side << 7);
          rid[i] = 2 * rid[i] + side;
        }
      });
      next.resize(2 * R);
      for (size_t r = 0; r < R; ++r) {
        const uint32_t m = mid_of(rg[r].s, rg[r].e);
        next[2 * r] = Range{rg[r].s, m};
        next[2 * r + 1] = Range{m, rg[r].e};
      }
      // stable partition of every list inside every range, recording the halves of the next level; the threads
      // take disjoint ranges (their ids are disjoint: no byte of hb is written by both); one range: one thread
      const int ntp = R >= 2 ? nt : 1;
      uint8_t* const H = hb.data();
      par2(ntp, [&](int t) {
        const size_t r0 = t == 0 ? 0 : R / 2, r1 = (ntp == 1 || t == 1) ? R : R / 2;
        for (size_t r = r0; r < r1; ++r) {
          const uint32_t s = rg[r].s, e = rg[r].e, m = mid_of(s, e);
          const uint32_t lm = mid_of(s, m), rm = mid_of(m, e);
          for (int a = 0; a < 3; ++a) {
            const uint32_t* S = L[a];
            uint32_t* T = D[a];
            const uint8_t bit = uint8_t(1u << a);
            uint32_t l = s, q = m;
            for (uint32_t p = s; p < e; ++p) {  // branch free, as in split()
              if (p + kPrefetch < e) __builtin_prefetch(H + S[p + kPrefetch], 1);  // hb[id]: a cache miss each
              const uint32_t id = S[p];
              const uint32_t f = H[id] >> 7;
              const uint32_t pos = f ? q : l;
              T[pos] = id;
              H[id] = uint8_t(H[id] | (pos >= (f ? rm : lm) ? bit : 0));
              q += f;
              l += 1 - f;
            }
          }
        }
      });
      std::swap(L, D);
      rg.swap(next);
    }
  }

  // every range now has at most kLocalMax boxes: compact problems, the threads taking halves of the ranges
  {
    const uint32_t biggest = std::min(n, kLocalMax);
    const int ntl = rg.size() >= 2 ? nt : 1;
    std::vector<Local> lc(ntl);
    for (Local& l : lc) l.reserve(biggest);
    par2(ntl, [&](int t) {
      const size_t R = rg.size(), r0 = t == 0 ? 0 : R / 2, r1 = (ntl == 1 || t == 1) ? R : R / 2;
      for (size_t r = r0; r < r1; ++r) solve_local(lc[t], lo, hi, L, loc.data(), rg[r].s, rg[r].e, out32.data());
    });
  }
  for (uint32_t i = 0; i < n; ++i) out[i] = out32[i];
  return 0;
}

}  // namespace

#define HAIRLOOK_ORDER_API __attribute__((visibility("default")))

extern "C" {

// Version of this C ABI; bumped when a signature or the order changes.
HAIRLOOK_ORDER_API int hairlook_order_abi_version(void) { return 1; }

// out[n] (int64) = the SAH count-median order of the boxes [lo[i], hi[i]] (row-major n x 3 float64, no NaN).
// threads: 1, or 2 to split the work between two threads (the same order either way).
// Returns 0; 1 out of memory or another failure; 2 n out of range (more than 2^32 - 1 boxes).
HAIRLOOK_ORDER_API int hairlook_sah_median_order(const double* lo, const double* hi, int64_t n, int64_t* out,
                                                 int threads) {
  try {
    return order(lo, hi, n, out, threads);
  } catch (...) {
    return 1;
  }
}

}  // extern "C"
