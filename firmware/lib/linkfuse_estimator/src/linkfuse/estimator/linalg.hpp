// Small fixed-size dense linear algebra that never allocates.
// Eigen's llt()/solve() pull malloc into MCU links even at fixed size, so the filter uses these.
#pragma once

#include <cmath>

#include "types.hpp"

namespace linkfuse::est {

// In-place Cholesky A = L L^T; the lower triangle of A receives L, the strict upper triangle is
// zeroed. Returns false (A unchanged in meaning, partially overwritten) when A is not symmetric
// positive definite to working precision or holds a non-finite value.
template <typename S, int M>
bool choleskyInPlace(Mat<S, M, M>& a) {
  for (int j = 0; j < M; ++j) {
    S d = a(j, j);
    for (int k = 0; k < j; ++k) d -= a(j, k) * a(j, k);
    if (!(d > S(0)) || !std::isfinite(d)) return false;  // also catches NaN
    const S l_jj = std::sqrt(d);
    a(j, j) = l_jj;
    for (int i = j + 1; i < M; ++i) {
      S v = a(i, j);
      for (int k = 0; k < j; ++k) v -= a(i, k) * a(j, k);
      a(i, j) = v / l_jj;
    }
    for (int i = 0; i < j; ++i) a(i, j) = S(0);
  }
  return true;
}

// Solves (L L^T) X = B in place for K right-hand sides, L from choleskyInPlace.
template <typename S, int M, int K>
void choleskySolveInPlace(const Mat<S, M, M>& l, Mat<S, M, K>& b) {
  for (int c = 0; c < K; ++c) {
    for (int i = 0; i < M; ++i) {  // forward: L y = b
      S v = b(i, c);
      for (int k = 0; k < i; ++k) v -= l(i, k) * b(k, c);
      b(i, c) = v / l(i, i);
    }
    for (int i = M - 1; i >= 0; --i) {  // backward: L^T x = y
      S v = b(i, c);
      for (int k = i + 1; k < M; ++k) v -= l(k, i) * b(k, c);
      b(i, c) = v / l(i, i);
    }
  }
}

template <typename D>
inline bool allFinite(const Eigen::MatrixBase<D>& m) {
  for (int j = 0; j < m.cols(); ++j)
    for (int i = 0; i < m.rows(); ++i)
      if (!std::isfinite(m(i, j))) return false;
  return true;
}

}  // namespace linkfuse::est
