// Central finite differences for Jacobian tests.
#pragma once

#include <Eigen/Core>

namespace linkfuse::test {

// J(:, k) = (f(x + h e_k) - f(x - h e_k)) / 2h for a function f: R^n -> R^m.
template <int M, int N, typename F>
Eigen::Matrix<double, M, N> centralDiff(F f, const Eigen::Matrix<double, N, 1>& x, double h = 1e-6) {
  Eigen::Matrix<double, M, N> j;
  for (int k = 0; k < N; ++k) {
    Eigen::Matrix<double, N, 1> xp = x, xm = x;
    xp(k) += h;
    xm(k) -= h;
    j.col(k) = (f(xp) - f(xm)) / (2 * h);
  }
  return j;
}

// Largest absolute difference relative to max(1, largest entry of the reference).
template <typename A, typename B>
double relMaxError(const A& analytic, const B& numeric) {
  const double scale = std::max(1.0, numeric.cwiseAbs().maxCoeff());
  return (analytic - numeric).cwiseAbs().maxCoeff() / scale;
}

}  // namespace linkfuse::test
