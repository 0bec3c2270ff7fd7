// Fused CPU kernel of multi-level deformable attention sampling (impl="fused" of unim2ae.ops.deform_attn).
//
// One loop per (batch, head) does, per query and sample, the corner indices and weights, the gather and the
// weighted sum (forward), or the corner dot products and the value-gradient accumulation (backward), with
// nothing materialised in between. Tasks are (batch, head) pairs: the value-gradient rows of one head are
// written by that head's task only, so the backward needs neither atomics nor per-thread copies.
//
// Conventions are those of the Python reference (grid_sample, align_corners=False, zero padding):
//   value              (B, H, S, Dh)         head-major, contiguous (one head's keys are one block: the
//                                            samples of nearby queries then stay in the cache)
//   spatial_shapes     (Lv, d)  int64        slowest axis first: (H, W) or (D, H, W)
//   level_start        (Lv,)    int64
//   sampling_locations (B, Q, H, Lv, K, d)   normalised [0, 1], fastest axis first: (x, y[, z])
//   attention_weights  (B, Q, H, Lv, K)
//   out                (B, Q, H, Dh)
// A coordinate t lands at position p = t * size - 0.5; corners floor(p) and floor(p) + 1 with weights 1 - f
// and f (f = p - floor(p)); a corner outside [0, size) has weight 0 and contributes nothing.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <vector>

namespace {

constexpr int kMaxDims = 3;
constexpr int kMaxCorners = 1 << kMaxDims;

struct Level {
  int64_t size[kMaxDims];    // fastest axis first (x, y, z)
  int64_t stride[kMaxDims];  // in keys: 1, size_x, size_x * size_y
  int64_t start;
};

// The valid corners of one sample: key index within the level, weight, and d weight / d t per axis.
template <typename T>
struct Corners {
  int n = 0;
  int64_t key[kMaxCorners];
  T w[kMaxCorners];
  T dw[kMaxCorners][kMaxDims];
};

// D: the number of axes (2 or 3, a compile-time constant so the loops unroll); kGrad: also d w / d t.
template <typename T, int D, bool kGrad>
inline void corners_of(const T* t, const Level& lv, Corners<T>& c) {
  int64_t i0[D];
  T w_axis[D][2], dw_axis[D][2];
  bool ok[D][2];
  for (int a = 0; a < D; ++a) {
    const T size = static_cast<T>(lv.size[a]);
    const T p = t[a] * size - T(0.5);
    const T fl = std::floor(p);
    const T f = p - fl;
    i0[a] = static_cast<int64_t>(fl);
    w_axis[a][0] = T(1) - f;
    w_axis[a][1] = f;
    dw_axis[a][0] = -size;
    dw_axis[a][1] = size;
    ok[a][0] = i0[a] >= 0 && i0[a] < lv.size[a];
    ok[a][1] = i0[a] + 1 >= 0 && i0[a] + 1 < lv.size[a];
  }
  c.n = 0;
  for (int bits = 0; bits < (1 << D); ++bits) {
    bool valid = true;
    int64_t key = 0;
    T w = T(1);
    for (int a = 0; a < D; ++a) {
      const int b = (bits >> a) & 1;
      valid = valid && ok[a][b];
      key += (i0[a] + b) * lv.stride[a];
      w *= w_axis[a][b];
    }
    if (!valid) continue;
    if (kGrad) {
      for (int a = 0; a < D; ++a) {
        T g = dw_axis[a][(bits >> a) & 1];
        for (int e = 0; e < D; ++e)
          if (e != a) g *= w_axis[e][(bits >> e) & 1];
        c.dw[c.n][a] = g;
      }
    }
    c.key[c.n] = key;
    c.w[c.n] = w;
    ++c.n;
  }
}

// The two inner loops over a head's channels (vectorised: -fopenmp-simd, no OpenMP runtime).
template <typename T>
inline T dot_product(const T* x, const T* y, int64_t n) {
  T acc = 0;
#pragma omp simd reduction(+ : acc)
  for (int64_t e = 0; e < n; ++e) acc += x[e] * y[e];
  return acc;
}

template <typename T>
inline void axpy(T a, const T* x, T* y, int64_t n) {
#pragma omp simd
  for (int64_t e = 0; e < n; ++e) y[e] += a * x[e];
}

std::vector<Level> levels_of(const at::Tensor& spatial_shapes, const at::Tensor& level_start) {
  const int64_t Lv = spatial_shapes.size(0), d = spatial_shapes.size(1);
  const at::Tensor shapes_c = spatial_shapes.contiguous(), starts_c = level_start.contiguous();
  auto shp = shapes_c.accessor<int64_t, 2>();
  auto st = starts_c.accessor<int64_t, 1>();
  std::vector<Level> out(Lv);
  for (int64_t l = 0; l < Lv; ++l) {
    int64_t stride = 1;
    for (int64_t a = 0; a < d; ++a) {
      out[l].size[a] = shp[l][d - 1 - a];
      out[l].stride[a] = stride;
      stride *= out[l].size[a];
    }
    out[l].start = st[l];
  }
  return out;
}

void check_inputs(const at::Tensor& value, const at::Tensor& spatial_shapes, const at::Tensor& level_start,
                  const at::Tensor& loc, const at::Tensor& attn) {
  TORCH_CHECK(value.device().is_cpu() && loc.device().is_cpu() && attn.device().is_cpu(),
              "deform_attn fused: CPU tensors only");
  TORCH_CHECK(spatial_shapes.device().is_cpu() && level_start.device().is_cpu(),
              "deform_attn fused: spatial_shapes and level_start must be CPU tensors");
  TORCH_CHECK(value.dim() == 4 && loc.dim() == 6 && attn.dim() == 5, "deform_attn fused: bad ranks");
  TORCH_CHECK(value.is_contiguous() && loc.is_contiguous() && attn.is_contiguous(),
              "deform_attn fused: value, locations and weights must be contiguous");
  TORCH_CHECK(value.scalar_type() == loc.scalar_type() && value.scalar_type() == attn.scalar_type(),
              "deform_attn fused: value, locations and weights must share a dtype");
  TORCH_CHECK(loc.size(5) == 2 || loc.size(5) == 3, "deform_attn fused: 2 or 3 coordinates");
  // the loops index value, locations and weights from these sizes: a mismatch would read out of bounds
  const int64_t B = value.size(0), H = value.size(1), S = value.size(2), Lv = loc.size(3);
  TORCH_CHECK(loc.size(0) == B && loc.size(2) == H, "deform_attn fused: locations must be (B, Q, H, Lv, K, d) "
              "with value's B and H (value is head-major (B, H, S, Dh))");
  TORCH_CHECK(attn.sizes() == loc.sizes().slice(0, 5), "deform_attn fused: weights must be locations[..., 0]-shaped");
  TORCH_CHECK(spatial_shapes.dim() == 2 && spatial_shapes.size(0) == Lv && spatial_shapes.size(1) == loc.size(5) &&
                  spatial_shapes.scalar_type() == at::kLong,
              "deform_attn fused: spatial_shapes must be int64 (Lv, d) matching the locations");
  TORCH_CHECK(level_start.dim() == 1 && level_start.size(0) == Lv && level_start.scalar_type() == at::kLong,
              "deform_attn fused: level_start must be int64 (Lv,)");
  const at::Tensor shapes_c = spatial_shapes.contiguous(), starts_c = level_start.contiguous();
  auto shp = shapes_c.accessor<int64_t, 2>();
  auto st = starts_c.accessor<int64_t, 1>();
  for (int64_t l = 0; l < Lv; ++l) {
    int64_t n = 1;
    for (int64_t a = 0; a < shapes_c.size(1); ++a) n *= shp[l][a];
    TORCH_CHECK(st[l] >= 0 && st[l] + n <= S, "deform_attn fused: level ", l, " (keys ", st[l], " + ", n,
                ") lies outside value's S = ", S);
  }
}

template <typename scalar_t, int D>
void forward_loop(const scalar_t* v, const scalar_t* lp, const scalar_t* ap, scalar_t* op, const std::vector<Level>& levels,
                  int64_t B, int64_t H, int64_t S, int64_t Dh, int64_t Q, int64_t Lv, int64_t K) {
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    Corners<scalar_t> c;
    for (int64_t bh = begin; bh < end; ++bh) {
      const int64_t b = bh / H, h = bh % H;
      const scalar_t* vh = v + bh * S * Dh;  // this head's keys
      for (int64_t q = 0; q < Q; ++q) {
        const int64_t row = (b * Q + q) * H + h;  // (b, q, h)
        scalar_t* o = op + row * Dh;
        for (int64_t l = 0; l < Lv; ++l) {
          const scalar_t* vl = vh + levels[l].start * Dh;
          for (int64_t k = 0; k < K; ++k) {
            const int64_t s = (row * Lv + l) * K + k;
            const scalar_t a = ap[s];
            corners_of<scalar_t, D, false>(lp + s * D, levels[l], c);
            for (int j = 0; j < c.n; ++j) axpy(a * c.w[j], vl + c.key[j] * Dh, o, Dh);
          }
        }
      }
    }
  });
}

template <typename scalar_t, int D>
void backward_loop(const scalar_t* v, const scalar_t* lp, const scalar_t* ap, const scalar_t* go, scalar_t* gvp,
                   scalar_t* glp, scalar_t* gap, const std::vector<Level>& levels, int64_t B, int64_t H, int64_t S,
                   int64_t Dh, int64_t Q, int64_t Lv, int64_t K) {
  const bool need_dots = glp != nullptr || gap != nullptr;
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    Corners<scalar_t> c;
    for (int64_t bh = begin; bh < end; ++bh) {
      const int64_t b = bh / H, h = bh % H;
      for (int64_t q = 0; q < Q; ++q) {
        const int64_t row = (b * Q + q) * H + h;
        const scalar_t* g = go + row * Dh;
        for (int64_t l = 0; l < Lv; ++l) {
          const int64_t base = (bh * S + levels[l].start) * Dh;
          for (int64_t k = 0; k < K; ++k) {
            const int64_t s = (row * Lv + l) * K + k;
            const scalar_t a = ap[s];
            if (need_dots)
              corners_of<scalar_t, D, true>(lp + s * D, levels[l], c);
            else
              corners_of<scalar_t, D, false>(lp + s * D, levels[l], c);
            scalar_t g_attn = 0, g_loc[D] = {};
            for (int j = 0; j < c.n; ++j) {
              const int64_t off = base + c.key[j] * Dh;
              if (need_dots) {
                const scalar_t dot = dot_product(v + off, g, Dh);
                g_attn += c.w[j] * dot;
                for (int ax = 0; ax < D; ++ax) g_loc[ax] += c.dw[j][ax] * dot;
              }
              if (gvp != nullptr) axpy(a * c.w[j], g, gvp + off, Dh);
            }
            if (gap != nullptr) gap[s] = g_attn;
            if (glp != nullptr)
              for (int ax = 0; ax < D; ++ax) glp[s * D + ax] = a * g_loc[ax];
          }
        }
      }
    }
  });
}

at::Tensor fused_forward(const at::Tensor& value, const at::Tensor& spatial_shapes, const at::Tensor& level_start,
                         const at::Tensor& loc, const at::Tensor& attn) {
  check_inputs(value, spatial_shapes, level_start, loc, attn);
  const int64_t B = value.size(0), H = value.size(1), S = value.size(2), Dh = value.size(3);
  const int64_t Q = loc.size(1), Lv = loc.size(3), K = loc.size(4), d = loc.size(5);
  const auto levels = levels_of(spatial_shapes, level_start);
  auto out = at::zeros({B, Q, H, Dh}, value.options());
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "deform_attn_fused_forward", [&] {
    const scalar_t* v = value.data_ptr<scalar_t>();
    const scalar_t* lp = loc.data_ptr<scalar_t>();
    const scalar_t* ap = attn.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    if (d == 2)
      forward_loop<scalar_t, 2>(v, lp, ap, op, levels, B, H, S, Dh, Q, Lv, K);
    else
      forward_loop<scalar_t, 3>(v, lp, ap, op, levels, B, H, S, Dh, Q, Lv, K);
  });
  return out;
}

// Returns (grad_value, grad_loc, grad_attn); a gradient that is not needed is an empty (0-element) tensor.
std::tuple<at::Tensor, at::Tensor, at::Tensor> fused_backward(const at::Tensor& value, const at::Tensor& spatial_shapes,
                                                              const at::Tensor& level_start, const at::Tensor& loc,
                                                              const at::Tensor& attn, const at::Tensor& grad_out,
                                                              bool need_value, bool need_loc, bool need_attn) {
  check_inputs(value, spatial_shapes, level_start, loc, attn);
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.scalar_type() == value.scalar_type(),
              "deform_attn fused: grad_out must be contiguous and of value's dtype");
  const int64_t B = value.size(0), H = value.size(1), S = value.size(2), Dh = value.size(3);
  const int64_t Q = loc.size(1), Lv = loc.size(3), K = loc.size(4), d = loc.size(5);
  TORCH_CHECK(grad_out.numel() == B * Q * H * Dh, "deform_attn fused: grad_out must be (B, Q, H * Dh)");
  const auto levels = levels_of(spatial_shapes, level_start);
  const auto none = at::empty({0}, value.options());
  at::Tensor gv = need_value ? at::zeros_like(value) : none;
  at::Tensor gl = need_loc ? at::zeros_like(loc) : none;
  at::Tensor ga = need_attn ? at::zeros_like(attn) : none;
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "deform_attn_fused_backward", [&] {
    const scalar_t* v = value.data_ptr<scalar_t>();
    const scalar_t* lp = loc.data_ptr<scalar_t>();
    const scalar_t* ap = attn.data_ptr<scalar_t>();
    const scalar_t* go = grad_out.data_ptr<scalar_t>();
    scalar_t* gvp = need_value ? gv.data_ptr<scalar_t>() : nullptr;
    scalar_t* glp = need_loc ? gl.data_ptr<scalar_t>() : nullptr;
    scalar_t* gap = need_attn ? ga.data_ptr<scalar_t>() : nullptr;
    if (d == 2)
      backward_loop<scalar_t, 2>(v, lp, ap, go, gvp, glp, gap, levels, B, H, S, Dh, Q, Lv, K);
    else
      backward_loop<scalar_t, 3>(v, lp, ap, go, gvp, glp, gap, levels, B, H, S, Dh, Q, Lv, K);
  });
  return {gv, gl, ga};
}

}  // namespace

TORCH_LIBRARY(unim2ae_deform_attn, m) {
  m.def("forward(Tensor value, Tensor spatial_shapes, Tensor level_start, Tensor loc, Tensor attn) -> Tensor");
  m.def("backward(Tensor value, Tensor spatial_shapes, Tensor level_start, Tensor loc, Tensor attn, "
        "Tensor grad_out, bool need_value, bool need_loc, bool need_attn) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(unim2ae_deform_attn, CPU, m) {
  m.impl("forward", &fused_forward);
  m.impl("backward", &fused_backward);
}
