// Coupled, oppositely facing magnetometers (thesis ch. 5), as a pure function kept outside the
// filter (like Fusion's calibration models).
//
// Sensor B is turned 180 deg about z relative to A, so for in-plane components (each chip's own
// frame)   z_A = f + c + n_A,   z_B = -f + c + n_B,
// where f is the field seen in A's frame and c an offset common to both chips' own frames.
// Two equations, two unknowns per axis:
//     f = (z_A - z_B) / 2,  Cov f = (S_A + S_B) / 4
//     c = (z_A + z_B) / 2,  Cov c = (S_A + S_B) / 4
// Deviation from the thesis (eq. 5.1), on purpose: it weighs the two readings by
// alpha = s_B^2 / (s_A^2 + s_B^2), which is the minimum-variance mean of two readings of the SAME
// quantity; here they read +f and -f, so alpha != 1/2 would leak (2 alpha - 1) f into c. With equal
// noise (the default) both agree. The weighted form is kept as `thesisCommonMode` for comparison.
//
// The heading of f has the angular uncertainty of the tangent cone from the origin to a disc of
// radius sigma_f around f (eq. 5.2): asin(sigma_f / |f|) ~= sigma_f / |f| for small sigma.
// What this does not remove: a field that differs between the two chips' positions (a gradient)
// or a real external field (it flips sign in B like Earth's does).
#pragma once

#include <cmath>

#include "types.hpp"

namespace linkfuse::est {

template <typename S>
struct CoupledPairResult {
  Vec2<S> field_a;          // in-plane field in A's frame, uT
  Vec2<S> common_offset;    // in-plane common-mode offset, uT
  S field_var_uT2 = S(0);   // per axis
  S heading_rad = S(0);     // atan2(f_y, f_x) in A's frame
  S heading_sigma_rad = S(0);
};

template <typename S>
inline CoupledPairResult<S> coupledPair(const Vec2<S>& z_a_uT, const Vec2<S>& z_b_uT, S var_a_uT2,
                                        S var_b_uT2) {
  CoupledPairResult<S> r;
  r.field_a = S(0.5) * (z_a_uT - z_b_uT);
  r.common_offset = S(0.5) * (z_a_uT + z_b_uT);
  r.field_var_uT2 = S(0.25) * (var_a_uT2 + var_b_uT2);
  r.heading_rad = std::atan2(r.field_a.y(), r.field_a.x());
  const S norm = r.field_a.norm();
  const S sigma = std::sqrt(r.field_var_uT2);
  r.heading_sigma_rad = (norm > sigma) ? std::asin(sigma / norm) : S(M_PI);
  return r;
}

// The thesis's weighted centre (eq. 5.1), for comparison only: biased by (2 alpha - 1) f.
template <typename S>
inline Vec2<S> thesisCommonMode(const Vec2<S>& z_a_uT, const Vec2<S>& z_b_uT, S var_a_uT2,
                                S var_b_uT2) {
  const S alpha = var_b_uT2 / (var_a_uT2 + var_b_uT2);
  return alpha * z_a_uT + (S(1) - alpha) * z_b_uT;
}

}  // namespace linkfuse::est
