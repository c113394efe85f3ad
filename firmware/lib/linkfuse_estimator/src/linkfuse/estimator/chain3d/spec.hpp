// Description of a 3D kinematic tree (thesis ch. 7): what a rig file (rigs/*.toml, parsed and
// checked by host/linkfuse/chain3d/rigfile.py) says, in the form the filter uses. The host writes
// it as a C++ header for a build that compiles one chain in (`linkfuse chain header`), or fills it
// through the binding.
//
// Frames and conventions:
// - Link 0 is the reference link: its pose comes from outside (OptiTrack, or a fixed mount). Its
//   frame is the "reference frame" of a chain that is fixed.
// - Joint j (0-based) connects link parent[j] to link j + 1; parents come first (parent[j] <= j).
// - The joint frame sits at pos_parent_m in the parent's frame, turned by R_parent_joint; the child
//   link's frame is the joint frame turned by the joint's own rotation Phi(q), and the child's
//   shape vectors (sensor positions, its own joints, markers) are measured from its proximal joint.
// - Hinge: Phi = Exp(theta a1). Two-axis ("elbow", thesis eq. 7.2): Phi = Exp(theta1 a1)
//   Exp(theta2 a2). Ball: a unit quaternion (no Euler angles); the filter's state is a
//   3-vector error delta on the right, Phi = Phi_hat Exp(delta), and the joint's rate is the child's
//   angular velocity relative to the parent, in child axes.
// - World: z up, gravity (0, 0, -g).
#pragma once

#include <cstdint>

#include "../types.hpp"

namespace linkfuse::est::c3d {

enum class JointType : std::uint8_t { kHinge = 1, kTwoAxis = 2, kBall = 3 };

inline constexpr int dofOf(JointType t) { return static_cast<int>(t); }

template <typename S>
struct JointSpec {
  JointType type = JointType::kHinge;
  int parent = 0;  // link index (0 = reference)
  Vec3<S> pos_parent_m = Vec3<S>::Zero();
  Mat3<S> R_parent_joint = Mat3<S>::Identity();
  Vec3<S> axis1 = Vec3<S>::UnitZ(), axis2 = Vec3<S>::UnitX();  // joint frame, unit
  // Initial pose: hinge/two-axis angles (rad), ball quaternion (w, x, y, z).
  S q0[4] = {S(0), S(0), S(0), S(0)};
  // Limits of hinge/two-axis angles (rad); min > max switches a limit off.
  S q_min[2] = {S(1), S(1)}, q_max[2] = {S(-1), S(-1)};
};

template <typename S>
struct ImuSpec {
  int link = 1;
  Vec3<S> pos_link_m = Vec3<S>::Zero();
  Mat3<S> R_link_sensor = Mat3<S>::Identity();  // sensor axes -> link axes
  // The mount's magnetometer pair (calibrated readings): chip A's axes -> link axes; chip B is
  // A turned 180 deg about z (as on the planar mounts). has_mag = false: no magnetometer rows.
  bool has_mag = false;
  Mat3<S> R_link_mag_a = Mat3<S>::Identity();
};

// A chain within compiled maxima: kMaxJoints joints, kMaxImus IMUs.
template <int kMaxJoints, int kMaxImus, typename S>
struct ChainSpec {
  int n_joints = 0;
  int n_imus = 0;
  JointSpec<S> joints[kMaxJoints];
  ImuSpec<S> imus[kMaxImus];

  int dof() const {
    int d = 0;
    for (int j = 0; j < n_joints; ++j) d += dofOf(joints[j].type);
    return d;
  }
};

// The reference link's motion at one instant (from OptiTrack, differentiated; or all zero with
// an identity rotation for a fixed reference): orientation, position, angular velocity and acceleration,
// and the acceleration of its origin, all in world axes.
template <typename S>
struct ReferenceMotion {
  Mat3<S> R_world_ref = Mat3<S>::Identity();
  Vec3<S> pos_m = Vec3<S>::Zero();
  Vec3<S> omega_rad_s = Vec3<S>::Zero();
  Vec3<S> alpha_rad_s2 = Vec3<S>::Zero();
  Vec3<S> accel_m_s2 = Vec3<S>::Zero();
};

}  // namespace linkfuse::est::c3d
