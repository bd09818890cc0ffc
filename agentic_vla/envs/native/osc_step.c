/* One 20 Hz control step of robosuite's OSC_POSE controller and Panda gripper, run at every
 * physics substep inside one call into MuJoCo.
 *
 * robosuite computes the same torques in Python at each of the 25 substeps, with two extra
 * mj_forward calls per substep; here each substep is mj_step1 (position and velocity stages, the
 * state robosuite's controller reads after its forward), the controller, then mj_step2 (actuation,
 * constraints, Euler integration). The equations follow robosuite 1.4.0's osc.py, control_utils.py
 * (opspace_matrices, nullspace_torques, orientation_error) and the Panda gripper's speed ramp; the
 * goal, once per control step, follows its set_goal (scale_action, set_goal_position/orientation).
 *
 * No global state: everything a call needs comes in through its arguments, so distinct
 * (model, data) pairs may be stepped from distinct threads; one mjData must never be stepped by
 * two threads at once.
 */
#include <float.h>
#include <math.h>
#include <string.h>

#include <mujoco/mujoco.h>

#define AVLA_MAX_ARM 7
#define AVLA_MAX_GRIP 2
#define AVLA_ABI 3

typedef struct {
  int n_arm;                          /* arm joints driven by torque actuators */
  int qpos_index[AVLA_MAX_ARM];
  int qvel_index[AVLA_MAX_ARM];
  int ctrl_index[AVLA_MAX_ARM];       /* arm actuators, in joint order */
  int n_grip;                         /* gripper actuators (Panda: 2 fingers) */
  int grip_ctrl_index[AVLA_MAX_GRIP];
  int site;                           /* the controller's end-effector site */
  double kp[6], kd[6];
  double torque_low[AVLA_MAX_ARM], torque_high[AVLA_MAX_ARM];
  double initial_joint[AVLA_MAX_ARM]; /* the nullspace posture target */
  double nullspace_kp;                /* robosuite's joint_kp = 10 */
  double grip_bias[AVLA_MAX_GRIP], grip_weight[AVLA_MAX_GRIP];
  double grip_speed;                  /* ramp per substep (Panda: 0.01) */
  double grip_direction[AVLA_MAX_GRIP];  /* Panda: (-1, +1) */
  /* robosuite's scale_action: clip to [input_min, input_max], then
   * (a - input_transform) * action_scale + output_transform */
  double input_min[6], input_max[6], action_scale[6], input_transform[6], output_transform[6];
} avla_osc_params;

int avla_abi_version(void) { return AVLA_ABI; }

/* In-place inverse of a small symmetric positive definite matrix (Cholesky). Returns 0 when the
 * matrix is not positive definite, so the caller can fall back to a pseudo-inverse. */
static int spd_inverse(double* a, int n) {
  double l[36], inv[36];
  memset(l, 0, sizeof(l));
  for (int j = 0; j < n; j++) {
    double s = a[j * n + j];
    for (int k = 0; k < j; k++) s -= l[j * n + k] * l[j * n + k];
    if (!(s > 0)) return 0;
    l[j * n + j] = sqrt(s);
    for (int i = j + 1; i < n; i++) {
      double t = a[i * n + j];
      for (int k = 0; k < j; k++) t -= l[i * n + k] * l[j * n + k];
      l[i * n + j] = t / l[j * n + j];
    }
  }
  for (int c = 0; c < n; c++) {           /* solve L L^T x = e_c */
    double y[6];
    for (int i = 0; i < n; i++) {
      double t = (i == c) ? 1.0 : 0.0;
      for (int k = 0; k < i; k++) t -= l[i * n + k] * y[k];
      y[i] = t / l[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) {
      double t = y[i];
      for (int k = i + 1; k < n; k++) t -= l[k * n + i] * inv[k * n + c];
      inv[i * n + c] = t / l[i * n + i];
    }
  }
  memcpy(a, inv, sizeof(double) * n * n);
  return 1;
}

/* Gauss-Jordan inverse with partial pivoting, for the 7x7 joint-space mass matrix. */
static int general_inverse(const double* a, double* inv, int n) {
  double w[AVLA_MAX_ARM * 2 * AVLA_MAX_ARM];
  int m2 = 2 * n;
  for (int i = 0; i < n; i++)
    for (int j = 0; j < m2; j++)
      w[i * m2 + j] = (j < n) ? a[i * n + j] : (j - n == i ? 1.0 : 0.0);
  for (int c = 0; c < n; c++) {
    int p = c;
    for (int r = c + 1; r < n; r++)
      if (fabs(w[r * m2 + c]) > fabs(w[p * m2 + c])) p = r;
    if (w[p * m2 + c] == 0) return 0;
    if (p != c)
      for (int j = 0; j < m2; j++) {
        double t = w[c * m2 + j]; w[c * m2 + j] = w[p * m2 + j]; w[p * m2 + j] = t;
      }
    double d = w[c * m2 + c];
    for (int j = 0; j < m2; j++) w[c * m2 + j] /= d;
    for (int r = 0; r < n; r++) {
      if (r == c) continue;
      double f = w[r * m2 + c];
      if (f == 0) continue;
      for (int j = 0; j < m2; j++) w[r * m2 + j] -= f * w[c * m2 + j];
    }
  }
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) inv[i * n + j] = w[i * m2 + n + j];
  return 1;
}

/* res (r x r) = A (r x n) B (n x n) A^T */
static void sandwich(const double* a, const double* b, double* res, int r, int n) {
  double ab[6 * AVLA_MAX_ARM];
  for (int i = 0; i < r; i++)
    for (int j = 0; j < n; j++) {
      double s = 0;
      for (int k = 0; k < n; k++) s += a[i * n + k] * b[k * n + j];
      ab[i * n + j] = s;
    }
  for (int i = 0; i < r; i++)
    for (int j = 0; j < r; j++) {
      double s = 0;
      for (int k = 0; k < n; k++) s += ab[i * n + k] * a[j * n + k];
      res[i * r + j] = s;
    }
}

/* The arm's block of the joint-space inertia, read from MuJoCo's sparse qM: row i holds
 * M(i, i), M(i, parent(i)), M(i, parent(parent(i))), ... from dof_Madr[i] on (what mj_fullM reads),
 * so the whole nv x nv matrix never has to be expanded. */
static void arm_mass(const mjModel* m, const mjData* d, const avla_osc_params* p, double* M) {
  const int n = p->n_arm;
  memset(M, 0, sizeof(double) * n * n);
  for (int a = 0; a < n; a++) {
    int i = p->qvel_index[a], adr = m->dof_Madr[i];
    for (int j = i; j >= 0; j = m->dof_parentid[j], adr++)
      for (int b = 0; b < n; b++)
        if (p->qvel_index[b] == j) {
          M[a * n + b] = d->qM[adr];
          M[b * n + a] = d->qM[adr];
        }
  }
}

static void cross(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

/* The torques robosuite's OSC.run_controller returns, clipped to the actuator limits, written to
 * ctrl; then the gripper ramp. Reads d after mj_step1 (kinematics, qM, qfrc_bias current).
 * Returns 0, leaving ctrl as it was, if a matrix it inverts is singular. */
static int osc_control(const mjModel* m, mjData* d, const avla_osc_params* p, const double* goal_pos,
                       const double* goal_ori, double grip_sign, double* grip_state) {
  const int nv = m->nv, n = p->n_arm;
  mj_markStack(d);
  mjtNum* jacp = mj_stackAllocNum(d, 3 * nv);
  mjtNum* jacr = mj_stackAllocNum(d, 3 * nv);
  mj_jacSite(m, d, jacp, jacr, p->site);

  double J[6 * AVLA_MAX_ARM], M[AVLA_MAX_ARM * AVLA_MAX_ARM], Minv[AVLA_MAX_ARM * AVLA_MAX_ARM];
  double vel[6] = {0, 0, 0, 0, 0, 0};
  for (int r = 0; r < 3; r++) {
    for (int k = 0; k < nv; k++) {   /* site velocity over every dof, as robosuite's J @ qvel */
      vel[r] += jacp[r * nv + k] * d->qvel[k];
      vel[3 + r] += jacr[r * nv + k] * d->qvel[k];
    }
    for (int j = 0; j < n; j++) {
      J[r * n + j] = jacp[r * nv + p->qvel_index[j]];
      J[(3 + r) * n + j] = jacr[r * nv + p->qvel_index[j]];
    }
  }
  mj_freeStack(d);
  arm_mass(m, d, p, M);
  if (!general_inverse(M, Minv, n)) return 0;

  /* Operational-space inertias: Lambda = (J M^-1 J^T)^-1 for the full, position and orientation rows. */
  double lam_full[36], lam_pos[9], lam_ori[9];
  sandwich(J, Minv, lam_full, 6, n);
  sandwich(J, Minv, lam_pos, 3, n);
  sandwich(J + 3 * n, Minv, lam_ori, 3, n);
  if (!spd_inverse(lam_full, 6) || !spd_inverse(lam_pos, 3) || !spd_inverse(lam_ori, 3)) return 0;

  const double* ee_pos = d->site_xpos + 3 * p->site;
  const double* R = d->site_xmat + 9 * p->site;  /* row-major: column c is (R[c], R[3+c], R[6+c]) */
  double ori_err[3] = {0, 0, 0};
  for (int c = 0; c < 3; c++) {
    double rc[3] = {R[c], R[3 + c], R[6 + c]};
    double rd[3] = {goal_ori[c], goal_ori[3 + c], goal_ori[6 + c]};
    double x[3];
    cross(rc, rd, x);
    for (int i = 0; i < 3; i++) ori_err[i] += 0.5 * x[i];
  }
  double force[3], moment[3], wrench[6];
  for (int i = 0; i < 3; i++) {
    force[i] = (goal_pos[i] - ee_pos[i]) * p->kp[i] + (-vel[i]) * p->kd[i];
    moment[i] = ori_err[i] * p->kp[3 + i] + (-vel[3 + i]) * p->kd[3 + i];
  }
  for (int i = 0; i < 3; i++) {
    wrench[i] = lam_pos[i * 3] * force[0] + lam_pos[i * 3 + 1] * force[1] + lam_pos[i * 3 + 2] * force[2];
    wrench[3 + i] = lam_ori[i * 3] * moment[0] + lam_ori[i * 3 + 1] * moment[1] + lam_ori[i * 3 + 2] * moment[2];
  }

  /* Nullspace: N = I - Jbar J with Jbar = M^-1 J^T Lambda; posture torques M (kp (q0 - q) - kv qd). */
  double MinvJt[AVLA_MAX_ARM * 6], Jbar[AVLA_MAX_ARM * 6], N[AVLA_MAX_ARM * AVLA_MAX_ARM];
  for (int i = 0; i < n; i++)
    for (int r = 0; r < 6; r++) {
      double s = 0;
      for (int k = 0; k < n; k++) s += Minv[i * n + k] * J[r * n + k];
      MinvJt[i * 6 + r] = s;
    }
  for (int i = 0; i < n; i++)
    for (int r = 0; r < 6; r++) {
      double s = 0;
      for (int k = 0; k < 6; k++) s += MinvJt[i * 6 + k] * lam_full[k * 6 + r];
      Jbar[i * 6 + r] = s;
    }
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) {
      double s = 0;
      for (int r = 0; r < 6; r++) s += Jbar[i * 6 + r] * J[r * n + j];
      N[i * n + j] = (i == j ? 1.0 : 0.0) - s;
    }
  const double kv = sqrt(p->nullspace_kp) * 2;
  double posture[AVLA_MAX_ARM], pose_torque[AVLA_MAX_ARM];
  for (int j = 0; j < n; j++)
    posture[j] = p->nullspace_kp * (p->initial_joint[j] - d->qpos[p->qpos_index[j]]) - kv * d->qvel[p->qvel_index[j]];
  for (int i = 0; i < n; i++) {
    double s = 0;
    for (int k = 0; k < n; k++) s += M[i * n + k] * posture[k];
    pose_torque[i] = s;
  }
  for (int j = 0; j < n; j++) {
    double tau = 0;
    for (int r = 0; r < 6; r++) tau += J[r * n + j] * wrench[r];
    tau += d->qfrc_bias[p->qvel_index[j]];
    double ns = 0;
    for (int k = 0; k < n; k++) ns += N[k * n + j] * pose_torque[k];
    tau += ns;
    if (tau < p->torque_low[j]) tau = p->torque_low[j];
    if (tau > p->torque_high[j]) tau = p->torque_high[j];
    d->ctrl[p->ctrl_index[j]] = tau;
  }
  for (int g = 0; g < p->n_grip; g++) {
    double s = grip_state[g] + p->grip_direction[g] * p->grip_speed * grip_sign;
    grip_state[g] = s < -1.0 ? -1.0 : (s > 1.0 ? 1.0 : s);
    d->ctrl[p->grip_ctrl_index[g]] = p->grip_bias[g] + p->grip_weight[g] * grip_state[g];
  }
  return 1;
}

/* robosuite's set_goal_orientation without limits: quat2mat(axisangle2quat(delta)) @ current
 * (row-major 3x3). robosuite runs quat2mat numba-compiled on a float32 copy of the quaternion;
 * the float32 steps below are its, bit for bit (the squared norm summed in double, as BLAS sdot
 * does), and NativeOSC checks them against robosuite's own before it uses them. */
void avla_goal_orientation(const double* delta, const double* current, double* goal) {
  double angle = sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]);
  double qd[4] = {1.0, 0.0, 0.0, 0.0};  /* (w, x, y, z), quat2mat's order */
  if (angle != 0.0) {                   /* math.isclose(angle, 0.0) is angle == 0 */
    double s = sin(angle / 2.0);
    qd[0] = cos(angle / 2.0);
    for (int i = 0; i < 3; i++) qd[1 + i] = delta[i] / angle * s;
  }
  float q[4];
  double norm2 = 0.0;
  for (int i = 0; i < 4; i++) {
    q[i] = (float)qd[i];
    float sq = q[i] * q[i];
    norm2 += (double)sq;
  }
  float n = (float)norm2;
  double r[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  if (!((double)n < 4.0 * DBL_EPSILON)) {  /* quat2mat: identity where n < EPS (not for NaN) */
    double scale = sqrt(2.0 / (double)n);
    for (int i = 0; i < 4; i++) q[i] = (float)((double)q[i] * scale);
    float q2[4][4];
    for (int i = 0; i < 4; i++)
      for (int j = 0; j < 4; j++) q2[i][j] = q[i] * q[j];
    /* float64 1.0 minus float32 terms is float64; float32 sums stay float32 */
    float e[6] = {q2[1][2] - q2[3][0], q2[1][3] + q2[2][0], q2[1][2] + q2[3][0],
                  q2[2][3] - q2[1][0], q2[1][3] - q2[2][0], q2[2][3] + q2[1][0]};
    r[0] = 1.0 - (double)q2[2][2] - (double)q2[3][3];
    r[1] = e[0];
    r[2] = e[1];
    r[3] = e[2];
    r[4] = 1.0 - (double)q2[1][1] - (double)q2[3][3];
    r[5] = e[3];
    r[6] = e[4];
    r[7] = e[5];
    r[8] = 1.0 - (double)q2[1][1] - (double)q2[2][2];
  }
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++)
      goal[i * 3 + j] = r[i * 3] * current[j] + r[i * 3 + 1] * current[3 + j] + r[i * 3 + 2] * current[6 + j];
}

/* robosuite's OSC set_goal for fixed-impedance delta pose control without position or
 * orientation limits: goal_pos = ee_pos + scaled delta; goal_ori is rewritten (and 1 returned)
 * unless the scaled rotation is all zeros, where robosuite keeps the previous goal. */
int avla_osc_goal(const avla_osc_params* p, const double* action, const double* ee_pos, const double* ee_mat,
                  double* goal_pos, double* goal_ori) {
  double delta[6];
  for (int i = 0; i < 6; i++) {
    double a = action[i];  /* np.clip: NaN stays NaN */
    if (a < p->input_min[i]) a = p->input_min[i];
    if (a > p->input_max[i]) a = p->input_max[i];
    delta[i] = (a - p->input_transform[i]) * p->action_scale[i] + p->output_transform[i];
  }
  for (int i = 0; i < 3; i++) goal_pos[i] = ee_pos[i] + delta[i];
  if (delta[3] == 0.0 && delta[4] == 0.0 && delta[5] == 0.0) return 0;  /* math.isclose(x, 0.0) */
  avla_goal_orientation(delta + 3, ee_mat, goal_ori);
  return 1;
}

/* The controller alone on a forwarded mjData (tests compare it with robosuite's torques). */
int avla_osc_control(const mjModel* m, mjData* d, const avla_osc_params* p, const double* goal_pos,
                     const double* goal_ori, double grip_command, double* grip_state) {
  double grip_sign = (grip_command > 0) - (grip_command < 0);
  return osc_control(m, d, p, goal_pos, goal_ori, grip_sign, grip_state);
}

/* The MuJoCo release whose mj_step1 / mj_fwdPosition sequence step1_reusing_position() repeats. */
#define AVLA_REUSE_MJ_VERSION 337

/* The inputs of the position stage that a control step can see change: where they equal the
 * snapshot taken after the last step's closing kinematics and collision, so do their outputs. */
static int snapshot_size(const mjModel* m) { return m->nq + 7 * m->nmocap; }

static void take_snapshot(const mjModel* m, const mjData* d, double* snap) {
  memcpy(snap, d->qpos, sizeof(double) * m->nq);
  memcpy(snap + m->nq, d->mocap_pos, sizeof(double) * 3 * m->nmocap);
  memcpy(snap + m->nq + 3 * m->nmocap, d->mocap_quat, sizeof(double) * 4 * m->nmocap);
}

static int matches_snapshot(const mjModel* m, const mjData* d, const double* snap) {
  /* The arena still holds the contacts alone (as mj_collision leaves it): no forward since. */
  if (d->parena != (size_t)d->ncon * sizeof(mjContact) || d->pstack != 0) return 0;
  return !memcmp(snap, d->qpos, sizeof(double) * m->nq)
      && !memcmp(snap + m->nq, d->mocap_pos, sizeof(double) * 3 * m->nmocap)
      && !memcmp(snap + m->nq + 3 * m->nmocap, d->mocap_quat, sizeof(double) * 4 * m->nmocap);
}

/* Whether mj_step1 may be replaced by step1_reusing_position(): the sequence below is MuJoCo
 * 3.3.7's; energy bookkeeping, flexes and thread pools (none in robosuite's scenes) are left to
 * mj_step1. */
static int reuse_supported(const mjModel* m, const mjData* d) {
  if (mj_version() != AVLA_REUSE_MJ_VERSION || mjENABLED(mjENBL_ENERGY) || m->nflex || d->threadpool) return 0;
  for (int i = 0; i < m->nsensor; i++)
    if (m->sensor_type[i] == mjSENS_E_POTENTIAL || m->sensor_type[i] == mjSENS_E_KINETIC) return 0;
  return 1;
}

/* mj_step1, after its mj_checkPos and mj_checkVel, for a state whose kinematics, com positions,
 * cameras, lights and contacts are current (mj_kinematics, mj_comPos, mj_camlight and
 * mj_collision ran on exactly this qpos and mocap, and nothing was allocated on the arena since):
 * the rest of mj_fwdPosition, then the rest of mj_step1, in MuJoCo 3.3.7's order. */
static void step1_reusing_position(const mjModel* m, mjData* d) {
  mj_flex(m, d);
  mj_tendon(m, d);
  mj_makeM(m, d);
  mj_factorM(m, d);
  mj_makeConstraint(m, d);
  mj_island(m, d);
  mj_transmission(m, d);
  mj_projectConstraint(m, d);
  mj_sensorPos(m, d);
  d->energy[0] = d->energy[1] = 0;  /* what mj_step1 does with energy disabled */
  mj_fwdVelocity(m, d);
  mj_sensorVel(m, d);
  if (mjcb_control) mjcb_control(m, d);
}

/* nstep substeps of (mj_step1, controller, mj_step2), then the part of mj_forward that describes
 * the state reached: body, site and camera poses, velocities and contacts (what observations,
 * predicates and cameras read). Forces, accelerations and sensors stay those of the last substep;
 * the next step recomputes everything, so the dynamics do not depend on this.
 *
 * snapshot (snapshot_size doubles) and reuse[2] belong to the caller: when reuse[0] is set and
 * the state still matches the snapshot, the first substep reuses that closing position stage
 * instead of computing it again (same values: the same functions on the same inputs), and
 * reuse[1] counts it. The caller clears reuse[0] whenever it may have changed the model or the
 * state behind this call.
 * With action (7 values) the goal is first computed from it at the current (forwarded) pose, as
 * avla_osc_goal, into goal_pos and goal_ori (which holds the previous goal orientation) and the
 * gripper command is action[6]; without (NULL), goal_pos, goal_ori and grip_command are used as given.
 * Returns the number of substeps whose controller failed (a singular matrix; 0 when all is well). */
int avla_osc_step(const mjModel* m, mjData* d, const avla_osc_params* p, const double* action,
                  double* goal_pos, double* goal_ori, double grip_command, double* grip_state, int nstep,
                  double* snapshot, int* reuse) {
  if (action) {
    avla_osc_goal(p, action, d->site_xpos + 3 * p->site, d->site_xmat + 9 * p->site, goal_pos, goal_ori);
    grip_command = action[6];
  }
  double grip_sign = (grip_command > 0) - (grip_command < 0);
  int failed = 0;
  int fresh = reuse[0] && reuse_supported(m, d) && matches_snapshot(m, d, snapshot);
  reuse[0] = 0;
  for (int i = 0; i < nstep; i++) {
    if (i == 0 && fresh) {
      mj_checkPos(m, d);  /* a bad state is reset to qpos0, which the snapshot then no longer matches */
      mj_checkVel(m, d);
      if (matches_snapshot(m, d, snapshot)) {
        step1_reusing_position(m, d);
        reuse[1]++;
      } else {
        mj_step1(m, d);
      }
    } else {
      mj_step1(m, d);
    }
    failed += !osc_control(m, d, p, goal_pos, goal_ori, grip_sign, grip_state);
    mj_step2(m, d);
  }
  mj_kinematics(m, d);
  mj_comPos(m, d);
  mj_camlight(m, d);
  mj_comVel(m, d);
  mj_collision(m, d);
  take_snapshot(m, d, snapshot);
  reuse[0] = 1;
  return failed;
}

int avla_snapshot_size(const mjModel* m) { return snapshot_size(m); }
