// The benchmark workload shared by the native and the ARM (QEMU) benchmarks: a straight chain
// spinning at 8 rad/s; every tick carries gyro, accelerometer and both magnetometers of every
// link (the proposed sensor set with the previous-step reference), so every update runs every
// step: the worst case per step.
#pragma once

#include <cmath>

#include <linkfuse_estimator.hpp>

namespace linkfuse::est {

template <int N, typename S>
Sample<N, S> spinSample(int k, S dt) {
  Sample<N, S> s;
  const S w = S(8);
  const S th = w * dt * S(k);
  S radius = S(0);
  for (int i = 0; i < N; ++i) {
    radius += S(0.25);
    s.gyro_rad_s[i] << S(0.001), S(-0.002), w + S(0.003) * std::sin(S(k));
    s.accel_m_s2[i] << -radius * w * w, S(0.01), S(9.80665);
    const S c = std::cos(th), sn = std::sin(th);
    const Vec2<S> m_link(c * S(20) + sn * S(5), -sn * S(20) + c * S(5));
    s.mag_a_uT[i] << m_link.x() + S(3), m_link.y() - S(2), S(-40);
    s.mag_b_uT[i] << -m_link.x() + S(3), -m_link.y() - S(2), S(-40);
    s.flags[i] = kSampleGyro | kSampleAccel | kSampleMagA | kSampleMagB;
  }
  return s;
}

// The planar filters' configuration: the proposed sensor set; with the calibration states (the
// fusion node's build) every option the node can switch on: field-state magnetometers, gyro scale
// and accelerometer offset states, adaptive rate noise.
template <int N, typename S, bool kCalib>
Params<N, S> benchParams() {
  auto p = sledRigParams<N, S>();
  p.sensors = proposedSensorSet();
  p.sensors.clamp_joint_limits = false;
  if (kCalib) {
    p.sensors.mag_model = MagModel::kFieldState;
    p.sensors.estimate_gyro_scale = true;
    p.sensors.estimate_accel_offset = true;
    p.sensors.adaptive_rate_noise = true;
  }
  return p;
}

}  // namespace linkfuse::est

// 3D chains: every IMU reads a spinning, accelerating body (gyro and accelerometer fresh every
// tick, nothing quasi-static), so every row of every IMU runs each step.
#include <linkfuse/chains/arm5.hpp>
#include <linkfuse/chains/dummy12.hpp>

namespace linkfuse::est {

template <typename Filter, typename S>
typename Filter::Sample chainSample(int k, int n_imus) {
  typename Filter::Sample s;
  for (int i = 0; i < n_imus; ++i) {
    const S ph = S(0.01) * S(k) + S(i);
    s.gyro_rad_s[i] << S(3) * std::sin(ph), S(2) * std::cos(ph), S(4);
    s.accel_m_s2[i] << S(12) * std::cos(ph), S(-5), S(9.80665) + S(3) * std::sin(ph);
    s.fresh[i] = 3;
  }
  return s;
}

}  // namespace linkfuse::est
