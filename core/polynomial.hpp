#pragma once
// Small polynomial helpers for reporting poles and zeros. Not real-time safe (dynamic sizes):
// used by the CLI and the state reports, never inside a sample step.

#include <Eigen/Eigenvalues>

#include <complex>
#include <vector>

namespace selftune {

/// Product of two polynomials given by coefficients in ascending powers of z^-1.
inline std::vector<double> poly_multiply(const std::vector<double>& p, const std::vector<double>& q) {
  std::vector<double> out(p.size() + q.size() - 1, 0.0);
  for (std::size_t i = 0; i < p.size(); ++i) {
    for (std::size_t j = 0; j < q.size(); ++j) out[i + j] += p[i] * q[j];
  }
  return out;
}

inline std::vector<double> poly_add(std::vector<double> p, const std::vector<double>& q) {
  if (q.size() > p.size()) p.resize(q.size(), 0.0);
  for (std::size_t i = 0; i < q.size(); ++i) p[i] += q[i];
  return p;
}

/// Roots in z of c0 + c1 z^-1 + ... + cn z^-n (c0 != 0), that is of c0 z^n + ... + cn:
/// eigenvalues of the companion matrix. Trailing zero coefficients give roots at the origin.
inline std::vector<std::complex<double>> poly_roots_z(const std::vector<double>& c) {
  std::size_t n = c.size();
  while (n > 1 && c[n - 1] == 0.0) --n;  // factors of z^-1: roots at 0
  std::vector<std::complex<double>> roots(c.size() - n, {0.0, 0.0});
  const std::size_t degree = n - 1;
  if (degree == 0) return roots;
  Eigen::MatrixXd companion = Eigen::MatrixXd::Zero(static_cast<Eigen::Index>(degree), static_cast<Eigen::Index>(degree));
  for (std::size_t j = 0; j < degree; ++j) companion(0, static_cast<Eigen::Index>(j)) = -c[j + 1] / c[0];
  for (std::size_t i = 1; i < degree; ++i) companion(static_cast<Eigen::Index>(i), static_cast<Eigen::Index>(i - 1)) = 1.0;
  const Eigen::EigenSolver<Eigen::MatrixXd> solver(companion, false);
  for (Eigen::Index i = 0; i < solver.eigenvalues().size(); ++i) roots.push_back(solver.eigenvalues()(i));
  return roots;
}

}  // namespace selftune
