/*
 * hd_standin.c -- stand-in for the OpenHaptics HD API with a simulated Touch.
 *
 * Build:  gcc -shared -fPIC -O2 -pthread hd_standin.c -o libhd_standin.so -lm
 * (devices/hdbuild.py does this, cached by source hash).
 *
 * What it models
 * --------------
 * - One device.  hdInitDevice(name) succeeds for any name except the
 *   configured bad name (default "Bad Device", error HD_DEVICE_FAULT), and
 *   fails with HD_DEVICE_ALREADY_INITIATED if the device is already open.
 *   The handle is 1.  NULL (HD_DEFAULT_DEVICE) is accepted.
 * - A LIFO error stack (like HD: hdGetError pops the most recent error;
 *   HD_SUCCESS when empty), 64 entries, oldest dropped on overflow.
 * - A scheduler thread (pthread) ticking at hdSetSchedulerRate (default
 *   1000 Hz) on absolute deadlines (clock_nanosleep TIMER_ABSTIME; after a
 *   stall longer than 50 periods it re-synchronises instead of bursting).
 *   Each tick: apply due injected errors, integrate the plant over the
 *   measured elapsed time, then run the scheduled callbacks in priority
 *   order (highest first).  Asynchronous callbacks run every tick until they
 *   return HD_CALLBACK_DONE or are unscheduled; a synchronous one runs each
 *   tick until it returns DONE (normally once) while its caller waits.
 *   hdUnschedule waits until the callback is not running (unless called
 *   from a callback), so the caller may free the callback afterwards.
 * - Frames: hdBeginFrame (outermost) snapshots the state and clears the
 *   pending command; hdSetDoublev(HD_CURRENT_FORCE / HD_CURRENT_JOINT_TORQUE)
 *   is only legal inside a frame (else HD_INVALID_OPERATION); hdEndFrame
 *   (outermost) commits the command to the motors.  A frame that sets
 *   nothing commits zero.  Force and joint torque add: at the commit the
 *   motor torque tau = J(q)^T F + tau_joint is computed at the joint angles
 *   of that moment (those the frame read) and held until the next commit
 *   (zero-order hold, as the project's simulator holds tau over a tick).
 *   The motors output only if hdEnable(HD_FORCE_OUTPUT) was called (off
 *   after hdInitDevice).
 * - Force limit: at commit, |F| > HD_NOMINAL_MAX_FORCE, or any
 *   |tau_joint| > HD_NOMINAL_MAX_FORCE * 0.135 m (fixed, whatever the
 *   geometry), raises
 *   HD_EXCEEDED_MAX_FORCE and that frame outputs zero (relative tolerance
 *   1e-6).
 * - Units: joint angles rad; position mm; velocity mm/s; force N; joint
 *   torque mN m (HD_CURRENT_JOINT_TORQUE, the driver-code convention).
 * - Fault injection (tests): hdStandinInjectError / hdStandinInjectNonFinite
 *   count down in scheduler ticks; HD_STANDIN_INJECT (parsed at hdInitDevice)
 *   schedules the same from the environment, and HD_STANDIN_REPORT makes
 *   hdDisableDevice write what the application commanded, split at the first
 *   injection, as JSON (see hd_standin.h).
 *
 * The simulated Touch: the project's model elsync_rt/models/touch3.py
 * ----------------------------------------------------------------------
 * Same formulas, same defaults, so that a simulation with touch3 and a run
 * against this stand-in agree (no identified Touch parameters exist; these
 * are touch3's documented assumptions).  Keep the two in sync.
 *
 *   M(q) qdd + C(q, qd) qd + F_d qd + G(q) = tau + tau_stops
 *
 *   M11 = a1 + a2 c2^2 + a3 c2 s3 + a4 s3^2,  M22 = a2,  M33 = a4,
 *   M23 = M32 = (a3/2) sin(q3 - q2),  M12 = M13 = 0;
 *   C = Christoffel matrix of M (touch3.coriolis), with m2 = dM11/dq2 =
 *   -2 a2 c2 s2 - a3 s2 s3, m3 = dM11/dq3 = a3 c2 c3 + 2 a4 s3 c3 and
 *   w = (a3/2) cos(q3 - q2):
 *     C = [[(m2 qd2 + m3 qd3)/2, m2 qd1/2, m3 qd1/2],
 *          [-m2 qd1/2, 0, w qd3], [-m3 qd1/2, -w qd2, 0]];
 *   F_d = diag(fd1, fd2, fd3);  G = (0, g1 cos q2, g2 sin q3).
 *   th = (a1 a2 a3 a4 g1 g2 fd1 fd2 fd3) defaults to touch3.DEFAULT_PARAMS,
 *   computed here from the same assumed physical values and with the same
 *   expressions (l1 = l2 = 0.135 m, m1 = m2 = 0.05 kg, I0 = 1e-3 kg m^2,
 *   g = 9.81 m/s^2, fd = 2e-3 N m s): a1 = 1.0e-3, a2 = 1.215e-3,
 *   a3 = 9.11e-4, a4 = 3.04e-4 kg m^2, g1 = 0.0993, g2 = 0.0331 N m.
 *   Settable with hdStandinSetModel.
 *   Joint stops (not in touch3; the device's mechanical limits) as stiff
 *   spring-dampers (2 N m/rad, 0.02 N m s/rad) outside waist +-0.98,
 *   shoulder 0..1.75, elbow -0.81..1.25 rad (touch3.JOINT_RANGES).
 *   Integration: classical RK4, substeps <= 1 ms, motor torque held, at most
 *   100 ms of real time per tick (hdStandinAdvance steps it by hand).
 *
 * Forward kinematics (touch3.fk; OpenHaptics' absolute elbow angle), in the
 * OpenHaptics device frame (x right, y up, z toward the user), metres:
 *   rho = l1 cos q2 + l2 sin q3,  h = l1 sin q2 - l2 cos q3,
 *   x = -sin q1 rho,  y = h + y0,  z = z0 - cos q1 rho,
 *   geo = (l1, l2, y0, z0) = touch3.DEFAULT_GEOMETRY = (0.135, 0.135, 0, 0.14)
 * (fk = 0 at touch3.CENTER_POSTURE), and J = df/dq = touch3.jacobian.
 * HD_CURRENT_POSITION reports 1000 * (x, y, z) mm, HD_CURRENT_VELOCITY
 * 1000 * J qd mm/s.  touch3's frame caveat applies: the z sign is the
 * project's choice and may be mirrored with respect to a real Touch.
 */
#define _GNU_SOURCE
#include "hd_standin.h"

#include <ctype.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <time.h>
#include <unistd.h>

#define TORQUE_ARM 0.135      /* m: joint torque limit = max force * this */
#define DEV_HANDLE 1u
#define MAX_CB 32
#define ERR_STACK 64
#define MAX_INJECT 16
#define FORCE_TOL 1e-6

/* ------------------------------------------------------------------ errors */
static pthread_mutex_t err_mu = PTHREAD_MUTEX_INITIALIZER;
static HDErrorInfo err_stack[ERR_STACK];
static int err_top = 0;

static void push_error(HDerror code, int internal, HHD h)
{
    pthread_mutex_lock(&err_mu);
    if (err_top == ERR_STACK) {
        memmove(&err_stack[0], &err_stack[1], sizeof(HDErrorInfo) * (ERR_STACK - 1));
        err_top--;
    }
    err_stack[err_top].errorCode = code;
    err_stack[err_top].internalErrorCode = internal;
    err_stack[err_top].hHD = h;
    err_top++;
    pthread_mutex_unlock(&err_mu);
}

HDErrorInfo hdGetError(void)
{
    HDErrorInfo e = {HD_SUCCESS, 0, HD_INVALID_HANDLE};
    pthread_mutex_lock(&err_mu);
    if (err_top > 0)
        e = err_stack[--err_top];
    pthread_mutex_unlock(&err_mu);
    return e;
}

const char *hdGetErrorString(HDerror code)
{
    switch (code) {
    case HD_SUCCESS: return "HD_SUCCESS: no error";
    case HD_INVALID_ENUM: return "HD_INVALID_ENUM: invalid parameter or capability";
    case HD_INVALID_VALUE: return "HD_INVALID_VALUE: invalid value";
    case HD_INVALID_OPERATION: return "HD_INVALID_OPERATION: operation not valid now";
    case HD_INVALID_INPUT_TYPE: return "HD_INVALID_INPUT_TYPE: wrong input type";
    case HD_BAD_HANDLE: return "HD_BAD_HANDLE: invalid device handle";
    case HD_WARM_MOTORS: return "HD_WARM_MOTORS: motors are warm, force reduced";
    case HD_EXCEEDED_MAX_FORCE: return "HD_EXCEEDED_MAX_FORCE: commanded force exceeded the nominal maximum";
    case HD_EXCEEDED_MAX_FORCE_IMPULSE: return "HD_EXCEEDED_MAX_FORCE_IMPULSE: force changed too fast";
    case HD_EXCEEDED_MAX_VELOCITY: return "HD_EXCEEDED_MAX_VELOCITY: device moved too fast";
    case HD_FORCE_ERROR: return "HD_FORCE_ERROR: force error";
    case HD_DEVICE_FAULT: return "HD_DEVICE_FAULT: device fault (stand-in)";
    case HD_DEVICE_ALREADY_INITIATED: return "HD_DEVICE_ALREADY_INITIATED: device already initialized";
    case HD_COMM_ERROR: return "HD_COMM_ERROR: communication error (stand-in)";
    case HD_COMM_CONFIG_ERROR: return "HD_COMM_CONFIG_ERROR: communication configuration error";
    case HD_TIMER_ERROR: return "HD_TIMER_ERROR: servo timer error";
    case HD_ILLEGAL_BEGIN: return "HD_ILLEGAL_BEGIN: illegal hdBeginFrame";
    case HD_ILLEGAL_END: return "HD_ILLEGAL_END: illegal hdEndFrame";
    case HD_FRAME_ERROR: return "HD_FRAME_ERROR: frame error";
    case HD_INVALID_PRIORITY: return "HD_INVALID_PRIORITY: invalid scheduler priority";
    case HD_SCHEDULER_FULL: return "HD_SCHEDULER_FULL: too many scheduled callbacks";
    case HD_INVALID_LICENSE: return "HD_INVALID_LICENSE: invalid license";
    default: return "unknown HD error";
    }
}

/* the names of the codes above (HD_STANDIN_INJECT accepts them; the report uses them) */
static const struct { HDerror code; const char *name; } ERROR_NAMES[] = {
    {HD_INVALID_ENUM, "HD_INVALID_ENUM"}, {HD_INVALID_VALUE, "HD_INVALID_VALUE"},
    {HD_INVALID_OPERATION, "HD_INVALID_OPERATION"}, {HD_INVALID_INPUT_TYPE, "HD_INVALID_INPUT_TYPE"},
    {HD_BAD_HANDLE, "HD_BAD_HANDLE"}, {HD_WARM_MOTORS, "HD_WARM_MOTORS"},
    {HD_EXCEEDED_MAX_FORCE, "HD_EXCEEDED_MAX_FORCE"},
    {HD_EXCEEDED_MAX_FORCE_IMPULSE, "HD_EXCEEDED_MAX_FORCE_IMPULSE"},
    {HD_EXCEEDED_MAX_VELOCITY, "HD_EXCEEDED_MAX_VELOCITY"}, {HD_FORCE_ERROR, "HD_FORCE_ERROR"},
    {HD_DEVICE_FAULT, "HD_DEVICE_FAULT"}, {HD_DEVICE_ALREADY_INITIATED, "HD_DEVICE_ALREADY_INITIATED"},
    {HD_COMM_ERROR, "HD_COMM_ERROR"}, {HD_COMM_CONFIG_ERROR, "HD_COMM_CONFIG_ERROR"},
    {HD_TIMER_ERROR, "HD_TIMER_ERROR"}, {HD_ILLEGAL_BEGIN, "HD_ILLEGAL_BEGIN"},
    {HD_ILLEGAL_END, "HD_ILLEGAL_END"}, {HD_FRAME_ERROR, "HD_FRAME_ERROR"},
    {HD_INVALID_PRIORITY, "HD_INVALID_PRIORITY"}, {HD_SCHEDULER_FULL, "HD_SCHEDULER_FULL"},
    {HD_INVALID_LICENSE, "HD_INVALID_LICENSE"},
};
#define N_ERROR_NAMES ((int)(sizeof ERROR_NAMES / sizeof ERROR_NAMES[0]))

static const char *error_name(HDerror code)
{
    for (int i = 0; i < N_ERROR_NAMES; i++)
        if (ERROR_NAMES[i].code == code)
            return ERROR_NAMES[i].name;
    return code == HD_SUCCESS ? "HD_SUCCESS" : NULL;
}

/* ------------------------------------------------------------------ device */
enum { INJ_ERROR = 1, INJ_NONFINITE = 2 };
#define MAX_EVENTS 16

/* Command windows of a session relative to the first injection that fired: frames committed up to
 * it ("before"), the first frame committed after it ("event": begun after the injection, but the
 * application only learns of an error at that frame's end), and every later frame ("after"). */
typedef struct { unsigned long long frames; double torque_mNm, force_N; } Window;

typedef struct {
    unsigned long long ticks;         /* scheduler ticks */
    unsigned long long frames;        /* frames committed */
    Window before, event, after;      /* max |requested| per window (see above) */
    long long event_frame;            /* frames committed when the first injection fired; -1: none */
    unsigned long long event_tick;
    unsigned long long trailing_zero; /* frames at the end that requested exactly zero */
    unsigned long long nonfinite_rejected;  /* hdSetDoublev calls refused for non-finite values */
    double last_req_force[3], last_req_torque_mNm[3];  /* what the last frame requested */
    int n_events;
    struct { char what[24]; unsigned long long tick, frame; } events[MAX_EVENTS];
} Stats;

typedef struct {
    /* configuration */
    double th[9];          /* touch3 parameters (a1 a2 a3 a4 g1 g2 fd1 fd2 fd3) */
    double geo[4];         /* touch3 geometry (l1 l2 y0 z0), m */
    double max_force, max_cont_force;
    char bad_name[128];
    HDerror bad_code;
    /* plant */
    double q[3], qd[3];
    double t_phys;         /* CLOCK_MONOTONIC seconds of the state; <0 = unset */
    /* api state */
    int initialized, current, force_enabled;
    int frame_depth;
    double frame_q[3], frame_qd[3];
    double pend_force[3], pend_torque_mNm[3];
    int pend_force_set, pend_torque_set;
    double force[3], torque_mNm[3];   /* committed command */
    double motor_tau[3];              /* N m, computed at the commit, held */
    double out_q[3];                  /* joint angles motor_tau was computed at */
    double last_force[3], last_torque_mNm[3];  /* last committed frame (kept after disable) */
    unsigned long long frames;        /* frames committed since load */
    HDerror fault;                    /* latched device-level fault, 0 = none */
    /* pending injections: an HD error (kind INJ_ERROR) or a non-finite joint reading
     * (INJ_NONFINITE: `value` on the joints of `mask`, bit j = joint j) */
    struct { int used, kind; HDerror code; int mask; double value; long countdown; } inject[MAX_INJECT];
    /* active non-finite reading (latched until hdInitDevice / hdStandinReset) */
    int nf_mask;
    double nf_value[3];
    /* per session (since hdInitDevice): what the application asked for, for hdStandinWriteReport */
    Stats st;
    char report_path[4096];           /* $HD_STANDIN_REPORT at hdInitDevice ("" = none) */
} Device;

static pthread_mutex_t dev_mu = PTHREAD_MUTEX_INITIALIZER;
static Device dev;
static int dev_defaults_done = 0;

static const double Q_LO[3] = {-0.98, 0.0, -0.81};
static const double Q_HI[3] = {0.98, 1.75, 1.25};
static const double K_STOP = 2.0, C_STOP = 0.02;

/* touch3.params_from_physical, same expressions (bitwise-equal defaults) */
static void params_from_physical(double l1, double l2, double m1, double m2, double I0,
                                 double g, double fd, double *th)
{
    th[0] = I0;
    th[1] = (m1 / 3.0 + m2) * l1 * l1;
    th[2] = m2 * l1 * l2;
    th[3] = m2 * l2 * l2 / 3.0;
    th[4] = (m1 / 2.0 + m2) * g * l1;
    th[5] = m2 * g * l2 / 2.0;
    th[6] = th[7] = th[8] = fd;
}

static void set_defaults_locked(void)
{
    /* touch3.ASSUMED_PHYSICAL -> DEFAULT_PARAMS; touch3.DEFAULT_GEOMETRY */
    params_from_physical(0.135, 0.135, 0.05, 0.05, 1.0e-3, 9.81, 2.0e-3, dev.th);
    dev.geo[0] = 0.135; dev.geo[1] = 0.135; dev.geo[2] = 0.0; dev.geo[3] = 0.14;
    dev.max_force = 3.3;
    dev.max_cont_force = 0.88;
    strcpy(dev.bad_name, "Bad Device");
    dev.bad_code = HD_DEVICE_FAULT;
    dev.q[0] = 0.0; dev.q[1] = 0.6; dev.q[2] = 0.2;
    dev.qd[0] = dev.qd[1] = dev.qd[2] = 0.0;
    memcpy(dev.out_q, dev.q, sizeof dev.q);
    for (int j = 0; j < 3; j++)
        dev.force[j] = dev.torque_mNm[j] = dev.motor_tau[j] = 0.0;
    dev.t_phys = -1.0;
    memset(dev.inject, 0, sizeof dev.inject);
    dev.nf_mask = 0;
    memset(&dev.st, 0, sizeof dev.st);
    dev.st.event_frame = -1;
    dev.report_path[0] = '\0';
    dev_defaults_done = 1;
}

static void ensure_defaults_locked(void)
{
    if (!dev_defaults_done)
        set_defaults_locked();
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* touch3.fk, m */
static void fk(const double *q, double *x)
{
    const double l1 = dev.geo[0], l2 = dev.geo[1], y0 = dev.geo[2], z0 = dev.geo[3];
    double rho = l1 * cos(q[1]) + l2 * sin(q[2]);
    double h = l1 * sin(q[1]) - l2 * cos(q[2]);
    x[0] = -sin(q[0]) * rho;
    x[1] = h + y0;
    x[2] = z0 - cos(q[0]) * rho;
}

/* touch3.jacobian: J[i][j] = dx_i / dq_j */
static void jacobian(const double *q, double J[3][3])
{
    const double l1 = dev.geo[0], l2 = dev.geo[1];
    double s1 = sin(q[0]), c1 = cos(q[0]);
    double s2 = sin(q[1]), c2 = cos(q[1]);
    double s3 = sin(q[2]), c3 = cos(q[2]);
    double rho = l1 * c2 + l2 * s3;
    J[0][0] = -c1 * rho; J[0][1] = s1 * l1 * s2; J[0][2] = -s1 * l2 * c3;
    J[1][0] = 0.0;       J[1][1] = l1 * c2;      J[1][2] = l2 * s3;
    J[2][0] = s1 * rho;  J[2][1] = c1 * l1 * s2; J[2][2] = -c1 * l2 * c3;
}

static int output_on_locked(void)
{
    return dev.initialized && dev.force_enabled && !dev.fault;
}

/* joint torque the motors apply now (N m): the one computed at the last
 * commit, held; zero when output is off or faulted */
static void motor_torque_locked(double *tau)
{
    if (!output_on_locked()) {
        tau[0] = tau[1] = tau[2] = 0.0;
        return;
    }
    memcpy(tau, dev.motor_tau, sizeof dev.motor_tau);
}

/* at a commit: tau = J(q)^T F + tau_joint at the current joint angles */
static void commit_motor_torque_locked(void)
{
    double J[3][3];
    jacobian(dev.q, J);
    for (int j = 0; j < 3; j++) {
        double s = 0.0;
        for (int i = 0; i < 3; i++)
            s += J[i][j] * dev.force[i];
        dev.motor_tau[j] = s + 1e-3 * dev.torque_mNm[j];
    }
    memcpy(dev.out_q, dev.q, sizeof dev.q);
}

/* touch3 forward dynamics plus the joint stops:
 * qdd = M^-1 (tau + tau_stops - C qd - F_d qd - G) */
static void forward_dynamics_locked(const double *q, const double *qd, const double *tau,
                                    double *qdd)
{
    const double *th = dev.th;
    double s2 = sin(q[1]), c2 = cos(q[1]);
    double s3 = sin(q[2]), c3 = cos(q[2]);
    double a1 = th[0], a2 = th[1], a3 = th[2], a4 = th[3];
    double M11 = a1 + a2 * c2 * c2 + a3 * c2 * s3 + a4 * s3 * s3;
    double M23 = 0.5 * a3 * sin(q[2] - q[1]);
    double m2 = -2.0 * a2 * c2 * s2 - a3 * s2 * s3;   /* dM11/dq2 */
    double m3 = a3 * c2 * c3 + 2.0 * a4 * s3 * c3;    /* dM11/dq3 */
    double w = 0.5 * a3 * cos(q[2] - q[1]);
    double Cqd[3];
    Cqd[0] = 0.5 * (m2 * qd[1] + m3 * qd[2]) * qd[0] + 0.5 * m2 * qd[0] * qd[1]
             + 0.5 * m3 * qd[0] * qd[2];
    Cqd[1] = -0.5 * m2 * qd[0] * qd[0] + w * qd[2] * qd[2];
    Cqd[2] = -0.5 * m3 * qd[0] * qd[0] - w * qd[1] * qd[1];
    double G[3] = {0.0, th[4] * c2, th[5] * s3};
    double r[3];
    for (int j = 0; j < 3; j++) {
        double ts = 0.0;
        if (q[j] < Q_LO[j])
            ts = K_STOP * (Q_LO[j] - q[j]) - C_STOP * qd[j];
        else if (q[j] > Q_HI[j])
            ts = K_STOP * (Q_HI[j] - q[j]) - C_STOP * qd[j];
        r[j] = tau[j] + ts - Cqd[j] - th[6 + j] * qd[j] - G[j];
    }
    qdd[0] = r[0] / M11;
    double det = a2 * a4 - M23 * M23;                 /* > 0 (set_model checks) */
    qdd[1] = (a4 * r[1] - M23 * r[2]) / det;
    qdd[2] = (a2 * r[2] - M23 * r[1]) / det;
}

/* advance the plant by dt (s): RK4, substeps <= 1 ms, motor torque held */
static void advance_locked(double dt)
{
    if (!(dt > 0.0))
        return;
    int n = (int)ceil(dt / 1e-3 - 1e-9);
    if (n < 1)
        n = 1;
    double h = dt / n;
    double tau[3];
    motor_torque_locked(tau);
    for (int k = 0; k < n; k++) {
        double *q = dev.q, *v = dev.qd;
        double k1q[3], k1v[3], k2q[3], k2v[3], k3q[3], k3v[3], k4q[3], k4v[3];
        double qt[3], vt[3];
        memcpy(k1q, v, sizeof k1q);
        forward_dynamics_locked(q, v, tau, k1v);
        for (int j = 0; j < 3; j++) {
            qt[j] = q[j] + 0.5 * h * k1q[j];
            vt[j] = v[j] + 0.5 * h * k1v[j];
        }
        memcpy(k2q, vt, sizeof k2q);
        forward_dynamics_locked(qt, vt, tau, k2v);
        for (int j = 0; j < 3; j++) {
            qt[j] = q[j] + 0.5 * h * k2q[j];
            vt[j] = v[j] + 0.5 * h * k2v[j];
        }
        memcpy(k3q, vt, sizeof k3q);
        forward_dynamics_locked(qt, vt, tau, k3v);
        for (int j = 0; j < 3; j++) {
            qt[j] = q[j] + h * k3q[j];
            vt[j] = v[j] + h * k3v[j];
        }
        memcpy(k4q, vt, sizeof k4q);
        forward_dynamics_locked(qt, vt, tau, k4v);
        for (int j = 0; j < 3; j++) {
            q[j] += h / 6.0 * (k1q[j] + 2.0 * k2q[j] + 2.0 * k3q[j] + k4q[j]);
            v[j] += h / 6.0 * (k1v[j] + 2.0 * k2v[j] + 2.0 * k3v[j] + k4v[j]);
        }
    }
}

static void integrate_locked(double t_now)
{
    if (dev.t_phys < 0.0) {
        dev.t_phys = t_now;
        return;
    }
    double dt = t_now - dev.t_phys;
    dev.t_phys = t_now;
    if (!(dt > 0.0))
        return;
    if (dt > 0.1)
        dt = 0.1;
    advance_locked(dt);
}

static int is_latching(HDerror c)
{
    return c == HD_DEVICE_FAULT || c == HD_COMM_ERROR || c == HD_COMM_CONFIG_ERROR ||
           c == HD_TIMER_ERROR;
}

static int is_force_error(HDerror c)
{
    return c >= HD_WARM_MOTORS && c <= HD_FORCE_ERROR;
}

static void zero_command_locked(void)
{
    for (int j = 0; j < 3; j++)
        dev.force[j] = dev.torque_mNm[j] = dev.motor_tau[j] = 0.0;
}

/* an injection fired: remember it for the report (the first one splits the command windows) */
static void note_event_locked(const char *what)
{
    Stats *st = &dev.st;
    if (st->event_frame < 0) {
        st->event_frame = (long long)st->frames;
        st->event_tick = st->ticks;
    }
    if (st->n_events < MAX_EVENTS) {
        snprintf(st->events[st->n_events].what, sizeof st->events[0].what, "%s", what);
        st->events[st->n_events].tick = st->ticks;
        st->events[st->n_events].frame = st->frames;
        st->n_events++;
    }
}

static void error_what(HDerror code, char *buf, size_t n)
{
    const char *nm = error_name(code);
    if (nm)
        snprintf(buf, n, "%s", nm);
    else
        snprintf(buf, n, "0x%04x", code);
}

static void nonfinite_what(int mask, double value, char *buf, size_t n)
{
    const char *v = isnan(value) ? "nan" : (value > 0 ? "inf" : "-inf");
    if (mask == 7)
        snprintf(buf, n, "%s", v);
    else
        snprintf(buf, n, "%s%d", v, mask == 1 ? 1 : mask == 2 ? 2 : 3);
}

/* from now on the joints of `mask` read `value` (HD_CURRENT_JOINT_ANGLES, and through them
 * HD_CURRENT_POSITION / HD_CURRENT_VELOCITY); the plant itself is unaffected */
static void activate_nonfinite_locked(int mask, double value)
{
    char what[24];
    for (int j = 0; j < 3; j++)
        if (mask & (1 << j))
            dev.nf_value[j] = value;
    dev.nf_mask |= mask;
    nonfinite_what(mask, value, what, sizeof what);
    note_event_locked(what);
}

static void raise_injected_locked(HDerror code)
{
    char what[24];
    error_what(code, what, sizeof what);
    note_event_locked(what);
    push_error(code, -(int)code, dev.initialized ? DEV_HANDLE : HD_INVALID_HANDLE);
    if (is_latching(code) && dev.initialized) {
        dev.fault = code;
        zero_command_locked();
    } else if (is_force_error(code)) {
        zero_command_locked();
    }
}

static void apply_injections_locked(void)
{
    dev.st.ticks++;
    for (int i = 0; i < MAX_INJECT; i++) {
        if (!dev.inject[i].used)
            continue;
        if (--dev.inject[i].countdown <= 0) {
            dev.inject[i].used = 0;
            if (dev.inject[i].kind == INJ_NONFINITE)
                activate_nonfinite_locked(dev.inject[i].mask, dev.inject[i].value);
            else
                raise_injected_locked(dev.inject[i].code);
        }
    }
}

/* queue (or, for after_ticks <= 0, fire) one injection; 0 if the queue is full */
static int schedule_locked(int kind, HDerror code, int mask, double value, long after_ticks)
{
    if (after_ticks <= 0) {
        if (kind == INJ_NONFINITE)
            activate_nonfinite_locked(mask, value);
        else
            raise_injected_locked(code);
        return 1;
    }
    for (int i = 0; i < MAX_INJECT; i++) {
        if (!dev.inject[i].used) {
            dev.inject[i].used = 1;
            dev.inject[i].kind = kind;
            dev.inject[i].code = code;
            dev.inject[i].mask = mask;
            dev.inject[i].value = value;
            dev.inject[i].countdown = after_ticks;
            return 1;
        }
    }
    return 0;
}

static int free_inject_slots_locked(void)
{
    int n = 0;
    for (int i = 0; i < MAX_INJECT; i++)
        n += !dev.inject[i].used;
    return n;
}

/* ------------------------------------------------- injection specs (HD_STANDIN_INJECT) */
typedef struct { int kind; HDerror code; int mask; double value; long ticks; } InjectItem;

static char spec_error[256];

static int ieq(const char *a, const char *b)
{
    for (; *a && *b; a++, b++)
        if (tolower((unsigned char)*a) != tolower((unsigned char)*b))
            return 0;
    return *a == *b;
}

/* WHAT of one item: a non-finite reading or an error code/name; 1 if understood */
static int parse_what(const char *w, InjectItem *it)
{
    const char *p = w;
    double v = 0.0;
    int sign = 1;
    if (*p == '+' || *p == '-') {
        sign = *p == '-' ? -1 : 1;
        p++;
    }
    if (strncasecmp(p, "nan", 3) == 0 && sign == 1 && w[0] != '+')
        v = NAN;
    else if (strncasecmp(p, "inf", 3) == 0)
        v = sign * INFINITY;
    if (v != 0.0 || isnan(v)) {
        p += 3;
        it->kind = INJ_NONFINITE;
        it->value = v;
        if (*p == '\0')
            it->mask = 7;
        else if (p[0] >= '1' && p[0] <= '3' && p[1] == '\0')
            it->mask = 1 << (p[0] - '1');
        else
            return 0;
        return 1;
    }
    unsigned long code;
    char *end = NULL;
    if (w[0] == '0' && (w[1] == 'x' || w[1] == 'X')) {
        errno = 0;
        code = strtoul(w + 2, &end, 16);
        if (errno || end == w + 2 || *end)
            return 0;
    } else if (isdigit((unsigned char)w[0])) {
        errno = 0;
        code = strtoul(w, &end, 10);
        if (errno || *end)
            return 0;
    } else {
        code = 0;
        for (int i = 0; i < N_ERROR_NAMES && !code; i++)
            if (ieq(w, ERROR_NAMES[i].name) || ieq(w, ERROR_NAMES[i].name + 3))
                code = ERROR_NAMES[i].code;
        if (!code)
            return 0;
    }
    if (code > 0xFFFFu || !error_name((HDerror)code) || code == HD_SUCCESS)
        return 0;
    it->kind = INJ_ERROR;
    it->code = (HDerror)code;
    return 1;
}

/* The whole spec or nothing: the number of items, or -1 with spec_error set. */
static int parse_spec(const char *spec, InjectItem *items, int max)
{
    int n = 0;
    const char *p = spec;
    spec_error[0] = '\0';
    for (;;) {
        while (*p == ',' || *p == ';' || isspace((unsigned char)*p))
            p++;
        if (!*p)
            break;
        const char *q = p;
        while (*q && *q != ',' && *q != ';' && !isspace((unsigned char)*q))
            q++;
        char tok[64];
        size_t len = (size_t)(q - p);
        if (len >= sizeof tok) {
            snprintf(spec_error, sizeof spec_error, "item too long: '%.*s...'", 40, p);
            return -1;
        }
        memcpy(tok, p, len);
        tok[len] = '\0';
        p = q;
        char *at = strchr(tok, '@');
        if (!at) {
            snprintf(spec_error, sizeof spec_error, "'%s': expected WHAT@TICKS (e.g. 0x0302@2000, "
                     "HD_DEVICE_FAULT@500, nan@2000, inf2@100)", tok);
            return -1;
        }
        *at = '\0';
        InjectItem it = {0, 0, 0, 0.0, 0};
        if (!parse_what(tok, &it)) {
            snprintf(spec_error, sizeof spec_error, "'%s': expected an HD error code (0x0302, 770, "
                     "HD_COMM_ERROR) or nan/inf/-inf with an optional joint 1-3 (nan2)", tok);
            return -1;
        }
        char *end = NULL;
        errno = 0;
        long ticks = strtol(at + 1, &end, 10);
        if (errno || end == at + 1 || *end || ticks < 0 || ticks > INT_MAX) {
            snprintf(spec_error, sizeof spec_error, "'%s@%s': expected a number of servo ticks >= 0",
                     tok, at + 1);
            return -1;
        }
        it.ticks = ticks;
        if (n == max) {
            snprintf(spec_error, sizeof spec_error, "more than %d pending injections", max);
            return -1;
        }
        items[n++] = it;
    }
    return n;
}

static void schedule_items_locked(const InjectItem *items, int n)
{
    for (int i = 0; i < n; i++)
        schedule_locked(items[i].kind, items[i].code, items[i].mask, items[i].value, items[i].ticks);
}

/* ------------------------------------------------------------ session report */
static void json_vec(FILE *f, const char *key, const double *v, int n)
{
    fprintf(f, "  \"%s\": [", key);
    for (int i = 0; i < n; i++) {
        if (isfinite(v[i]))
            fprintf(f, "%s%.17g", i ? ", " : "", v[i]);
        else
            fprintf(f, "%snull", i ? ", " : "");
    }
    fprintf(f, "],\n");
}

static void json_window(FILE *f, const char *key, const Window *w)
{
    fprintf(f, "  \"%s\": {\"frames\": %llu, \"max_abs_torque_mNm\": %.17g, \"max_abs_force_N\": %.17g},\n",
            key, w->frames, w->torque_mNm, w->force_N);
}

static int write_report_locked(const char *path, const char *when)
{
    if (!path || !*path)
        return 0;
    char tmp[4200];
    snprintf(tmp, sizeof tmp, "%s.tmp%ld", path, (long)getpid());
    FILE *f = fopen(tmp, "w");
    if (!f)
        return 0;
    const Stats *st = &dev.st;
    fprintf(f, "{\n  \"source\": \"hd_standin\",\n  \"written_at\": \"%s\",\n", when);
    fprintf(f, "  \"ticks\": %llu,\n  \"frames\": %llu,\n", st->ticks, st->frames);
    fprintf(f, "  \"event_frame\": %lld,\n  \"event_tick\": %llu,\n", st->event_frame,
            st->event_frame >= 0 ? st->event_tick : 0ULL);
    fprintf(f, "  \"events\": [");
    for (int i = 0; i < st->n_events; i++)
        fprintf(f, "%s{\"what\": \"%s\", \"tick\": %llu, \"frame\": %llu}", i ? ", " : "",
                st->events[i].what, st->events[i].tick, st->events[i].frame);
    fprintf(f, "],\n");
    json_window(f, "before", &st->before);
    json_window(f, "event", &st->event);
    json_window(f, "after", &st->after);
    fprintf(f, "  \"trailing_zero_frames\": %llu,\n  \"nonfinite_rejected\": %llu,\n",
            st->trailing_zero, st->nonfinite_rejected);
    json_vec(f, "last_requested_torque_mNm", st->last_req_torque_mNm, 3);
    json_vec(f, "last_requested_force_N", st->last_req_force, 3);
    json_vec(f, "last_committed_torque_mNm", dev.last_torque_mNm, 3);
    json_vec(f, "last_committed_force_N", dev.last_force, 3);
    json_vec(f, "held_motor_torque_Nm", dev.motor_tau, 3);
    const char *fn = dev.fault ? error_name(dev.fault) : NULL;
    fprintf(f, "  \"force_output_enabled\": %s,\n  \"nonfinite_reading\": %s,\n",
            dev.force_enabled ? "true" : "false", dev.nf_mask ? "true" : "false");
    if (fn)
        fprintf(f, "  \"fault\": \"%s\"\n}\n", fn);
    else if (dev.fault)
        fprintf(f, "  \"fault\": \"0x%04x\"\n}\n", dev.fault);
    else
        fprintf(f, "  \"fault\": null\n}\n");
    int ok = fflush(f) == 0;
    ok &= fclose(f) == 0;
    if (!ok || rename(tmp, path) != 0) {
        unlink(tmp);
        return 0;
    }
    return 1;
}

/* at a commit: account the frame's request (the application's, before any zeroing here) */
static void account_frame_locked(void)
{
    Stats *st = &dev.st;
    double mt = 0.0, mf = 0.0;
    for (int j = 0; j < 3; j++) {
        if (fabs(dev.pend_torque_mNm[j]) > mt)
            mt = fabs(dev.pend_torque_mNm[j]);
        if (fabs(dev.pend_force[j]) > mf)
            mf = fabs(dev.pend_force[j]);
    }
    st->frames++;
    Window *w = (st->event_frame < 0 || (long long)st->frames <= st->event_frame) ? &st->before
              : (long long)st->frames == st->event_frame + 1 ? &st->event : &st->after;
    w->frames++;
    if (mt > w->torque_mNm)
        w->torque_mNm = mt;
    if (mf > w->force_N)
        w->force_N = mf;
    st->trailing_zero = (mt == 0.0 && mf == 0.0) ? st->trailing_zero + 1 : 0;
    memcpy(st->last_req_torque_mNm, dev.pend_torque_mNm, sizeof st->last_req_torque_mNm);
    memcpy(st->last_req_force, dev.pend_force, sizeof st->last_req_force);
}

static int check_handle_locked(HHD h)
{
    if (!dev.initialized || h != DEV_HANDLE) {
        push_error(HD_BAD_HANDLE, 0, h);
        return 0;
    }
    return 1;
}

HHD hdInitDevice(const char *name)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    const char *nm = name ? name : "Default Device";
    if (dev.bad_name[0] && strcmp(nm, dev.bad_name) == 0) {
        push_error(dev.bad_code, -1, HD_INVALID_HANDLE);
        pthread_mutex_unlock(&dev_mu);
        return HD_INVALID_HANDLE;
    }
    if (dev.initialized) {
        push_error(HD_DEVICE_ALREADY_INITIATED, 0, DEV_HANDLE);
        pthread_mutex_unlock(&dev_mu);
        return HD_INVALID_HANDLE;
    }
    InjectItem items[MAX_INJECT];
    int n_items = 0;
    const char *spec = getenv("HD_STANDIN_INJECT");
    if (spec && *spec) {
        n_items = parse_spec(spec, items, free_inject_slots_locked());
        if (n_items < 0) {
            fprintf(stderr, "hd_standin: HD_STANDIN_INJECT=%s: %s\n", spec, spec_error);
            push_error(HD_INVALID_VALUE, -2, HD_INVALID_HANDLE);
            pthread_mutex_unlock(&dev_mu);
            return HD_INVALID_HANDLE;
        }
    }
    const char *rp = getenv("HD_STANDIN_REPORT");
    snprintf(dev.report_path, sizeof dev.report_path, "%s", rp ? rp : "");
    memset(&dev.st, 0, sizeof dev.st);
    dev.st.event_frame = -1;
    dev.nf_mask = 0;
    dev.initialized = 1;
    dev.current = 1;
    dev.force_enabled = 0;
    dev.fault = 0;
    dev.frame_depth = 0;
    zero_command_locked();
    memcpy(dev.out_q, dev.q, sizeof dev.q);
    memcpy(dev.frame_q, dev.q, sizeof dev.q);
    memcpy(dev.frame_qd, dev.qd, sizeof dev.qd);
    schedule_items_locked(items, n_items);
    pthread_mutex_unlock(&dev_mu);
    return DEV_HANDLE;
}

void hdDisableDevice(HHD h)
{
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h)) {
        if (dev.report_path[0] && !write_report_locked(dev.report_path, "hdDisableDevice"))
            fprintf(stderr, "hd_standin: cannot write HD_STANDIN_REPORT=%s\n", dev.report_path);
        dev.initialized = 0;
        dev.current = 0;
        dev.force_enabled = 0;
        dev.fault = 0;
        dev.frame_depth = 0;
        zero_command_locked();
    }
    pthread_mutex_unlock(&dev_mu);
}

void hdMakeCurrentDevice(HHD h)
{
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h))
        dev.current = 1;
    pthread_mutex_unlock(&dev_mu);
}

HHD hdGetCurrentDevice(void)
{
    pthread_mutex_lock(&dev_mu);
    HHD h = (dev.initialized && dev.current) ? DEV_HANDLE : HD_INVALID_HANDLE;
    pthread_mutex_unlock(&dev_mu);
    return h;
}

void hdBeginFrame(HHD h)
{
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h)) {
        if (dev.frame_depth++ == 0) {
            if (!(dev.fault == HD_COMM_ERROR || dev.fault == HD_COMM_CONFIG_ERROR)) {
                memcpy(dev.frame_q, dev.q, sizeof dev.q);
                memcpy(dev.frame_qd, dev.qd, sizeof dev.qd);
            }
            for (int j = 0; j < 3; j++)
                dev.pend_force[j] = dev.pend_torque_mNm[j] = 0.0;
            dev.pend_force_set = dev.pend_torque_set = 0;
        }
    }
    pthread_mutex_unlock(&dev_mu);
}

void hdEndFrame(HHD h)
{
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h)) {
        if (dev.frame_depth <= 0) {
            push_error(HD_ILLEGAL_END, 0, h);
        } else if (--dev.frame_depth == 0) {
            account_frame_locked();
            if (dev.fault) {
                zero_command_locked();
                push_error(dev.fault, -(int)dev.fault, h);
            } else {
                double fn = sqrt(dev.pend_force[0] * dev.pend_force[0] +
                                 dev.pend_force[1] * dev.pend_force[1] +
                                 dev.pend_force[2] * dev.pend_force[2]);
                double tmax_mNm = 1e3 * dev.max_force * TORQUE_ARM;
                int over = fn > dev.max_force * (1.0 + FORCE_TOL);
                for (int j = 0; j < 3; j++)
                    over |= fabs(dev.pend_torque_mNm[j]) > tmax_mNm * (1.0 + FORCE_TOL);
                if (over) {
                    zero_command_locked();
                    push_error(HD_EXCEEDED_MAX_FORCE, 0, h);
                } else {
                    memcpy(dev.force, dev.pend_force, sizeof dev.force);
                    memcpy(dev.torque_mNm, dev.pend_torque_mNm, sizeof dev.torque_mNm);
                }
            }
            commit_motor_torque_locked();
            memcpy(dev.last_force, dev.force, sizeof dev.force);
            memcpy(dev.last_torque_mNm, dev.torque_mNm, sizeof dev.torque_mNm);
            dev.frames++;
        }
    }
    pthread_mutex_unlock(&dev_mu);
}

static int known_cap(HDenum cap)
{
    return cap >= HD_FORCE_OUTPUT && cap <= HD_ONE_FRAME_LIMIT;
}

void hdEnable(HDenum cap)
{
    pthread_mutex_lock(&dev_mu);
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    else if (!known_cap(cap))
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    else if (cap == HD_FORCE_OUTPUT)
        dev.force_enabled = 1;
    pthread_mutex_unlock(&dev_mu);
}

void hdDisable(HDenum cap)
{
    pthread_mutex_lock(&dev_mu);
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    else if (!known_cap(cap))
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    else if (cap == HD_FORCE_OUTPUT)
        dev.force_enabled = 0;
    pthread_mutex_unlock(&dev_mu);
}

HDboolean hdIsEnabled(HDenum cap)
{
    pthread_mutex_lock(&dev_mu);
    HDboolean r = (HDboolean)(cap == HD_FORCE_OUTPUT && dev.initialized && dev.force_enabled);
    pthread_mutex_unlock(&dev_mu);
    return r;
}

void hdGetDoublev(HDenum pname, HDdouble *p)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (!dev.initialized) {
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
        pthread_mutex_unlock(&dev_mu);
        return;
    }
    /* inside a frame: the frame's snapshot; outside: the live state */
    const double *q = dev.frame_depth > 0 ? dev.frame_q : dev.q;
    const double *qd = dev.frame_depth > 0 ? dev.frame_qd : dev.qd;
    double q_nf[3], qd_nf[3];
    if (dev.nf_mask) {                       /* an injected non-finite reading */
        for (int j = 0; j < 3; j++) {
            int bad = (dev.nf_mask >> j) & 1;
            q_nf[j] = bad ? dev.nf_value[j] : q[j];
            qd_nf[j] = bad ? dev.nf_value[j] : qd[j];
        }
        q = q_nf;
        qd = qd_nf;
    }
    switch (pname) {
    case HD_CURRENT_JOINT_ANGLES:
        p[0] = q[0]; p[1] = q[1]; p[2] = q[2];
        break;
    case HD_CURRENT_GIMBAL_ANGLES:
        p[0] = p[1] = p[2] = 0.0;
        break;
    case HD_CURRENT_POSITION: {
        double x[3];
        fk(q, x);
        p[0] = 1e3 * x[0]; p[1] = 1e3 * x[1]; p[2] = 1e3 * x[2];
        break;
    }
    case HD_CURRENT_VELOCITY: {
        double J[3][3];
        jacobian(q, J);
        for (int i = 0; i < 3; i++)
            p[i] = 1e3 * (J[i][0] * qd[0] + J[i][1] * qd[1] + J[i][2] * qd[2]);
        break;
    }
    case HD_NOMINAL_MAX_FORCE:
        p[0] = dev.max_force;
        break;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE:
        p[0] = dev.max_cont_force;
        break;
    case HD_CURRENT_FORCE:
        memcpy(p, dev.frame_depth > 0 ? dev.pend_force : dev.force, 3 * sizeof(double));
        break;
    case HD_CURRENT_JOINT_TORQUE:
        memcpy(p, dev.frame_depth > 0 ? dev.pend_torque_mNm : dev.torque_mNm, 3 * sizeof(double));
        break;
    default:
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    }
    pthread_mutex_unlock(&dev_mu);
}

void hdSetDoublev(HDenum pname, const HDdouble *p)
{
    pthread_mutex_lock(&dev_mu);
    if (!dev.initialized) {
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    } else if (pname != HD_CURRENT_FORCE && pname != HD_CURRENT_JOINT_TORQUE) {
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    } else if (dev.frame_depth <= 0) {
        push_error(HD_INVALID_OPERATION, 0, DEV_HANDLE);
    } else if (!(isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]))) {
        dev.st.nonfinite_rejected++;
        push_error(HD_INVALID_VALUE, 0, DEV_HANDLE);
    } else if (pname == HD_CURRENT_FORCE) {
        memcpy(dev.pend_force, p, 3 * sizeof(double));
        dev.pend_force_set = 1;
    } else {
        memcpy(dev.pend_torque_mNm, p, 3 * sizeof(double));
        dev.pend_torque_set = 1;
    }
    pthread_mutex_unlock(&dev_mu);
}

/* --------------------------------------------------------------- scheduler */
typedef struct {
    HDSchedulerHandle handle;
    HDSchedulerCallback cb;
    void *data;
    HDushort prio;
    int sync, done, active;
} Entry;

static pthread_mutex_t sch_mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t sch_cv = PTHREAD_COND_INITIALIZER;
static Entry entries[MAX_CB];
static HDSchedulerHandle next_handle = 1;
static HDSchedulerHandle running_handle = 0;
static unsigned long rate_hz = 1000;
static int sch_running = 0, sch_stop = 0;
static pthread_t sch_thread;
static unsigned long long ticks = 0;

static int in_scheduler_thread(void)
{
    return sch_running && pthread_equal(pthread_self(), sch_thread);
}

static int cmp_prio(const void *a, const void *b)
{
    const Entry *x = a, *y = b;
    if (x->prio != y->prio)
        return x->prio > y->prio ? -1 : 1;
    return x->handle < y->handle ? -1 : (x->handle > y->handle);
}

static void run_tick(void)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    apply_injections_locked();
    integrate_locked(now_s());
    pthread_mutex_unlock(&dev_mu);

    Entry local[MAX_CB];
    int n = 0;
    pthread_mutex_lock(&sch_mu);
    ticks++;
    for (int i = 0; i < MAX_CB; i++)
        if (entries[i].active && !entries[i].done)
            local[n++] = entries[i];
    pthread_mutex_unlock(&sch_mu);
    qsort(local, (size_t)n, sizeof(Entry), cmp_prio);

    for (int k = 0; k < n; k++) {
        int idx = -1;
        pthread_mutex_lock(&sch_mu);
        for (int i = 0; i < MAX_CB; i++)
            if (entries[i].active && !entries[i].done && entries[i].handle == local[k].handle)
                idx = i;
        if (idx < 0) {                       /* unscheduled meanwhile */
            pthread_mutex_unlock(&sch_mu);
            continue;
        }
        running_handle = local[k].handle;
        pthread_mutex_unlock(&sch_mu);

        HDCallbackCode rc = local[k].cb(local[k].data);

        pthread_mutex_lock(&sch_mu);
        running_handle = 0;
        if (entries[idx].active && entries[idx].handle == local[k].handle && rc == HD_CALLBACK_DONE) {
            if (entries[idx].sync)
                entries[idx].done = 1;       /* the waiting caller frees it */
            else
                entries[idx].active = 0;
        }
        pthread_cond_broadcast(&sch_cv);
        pthread_mutex_unlock(&sch_mu);
    }
}

static void ts_add_ns(struct timespec *t, long ns)
{
    t->tv_nsec += ns;
    while (t->tv_nsec >= 1000000000L) {
        t->tv_nsec -= 1000000000L;
        t->tv_sec++;
    }
}

static void *scheduler_main(void *arg)
{
    (void)arg;
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    for (;;) {
        if (__atomic_load_n(&sch_stop, __ATOMIC_ACQUIRE))
            break;
        run_tick();
        pthread_mutex_lock(&sch_mu);
        long period_ns = (long)(1000000000UL / (rate_hz ? rate_hz : 1000));
        pthread_mutex_unlock(&sch_mu);
        ts_add_ns(&next, period_ns);
        struct timespec now;
        clock_gettime(CLOCK_MONOTONIC, &now);
        double behind = (double)(now.tv_sec - next.tv_sec) + 1e-9 * (double)(now.tv_nsec - next.tv_nsec);
        if (behind > 50.0 * 1e-9 * (double)period_ns)
            next = now;                      /* long stall: re-synchronise */
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) == EINTR) {
        }
    }
    return NULL;
}

void hdSetSchedulerRate(HDulong hz)
{
    if (hz < 1 || hz > 10000) {
        push_error(HD_INVALID_VALUE, 0, HD_INVALID_HANDLE);
        return;
    }
    pthread_mutex_lock(&sch_mu);
    rate_hz = hz;
    pthread_mutex_unlock(&sch_mu);
}

void hdStartScheduler(void)
{
    pthread_mutex_lock(&sch_mu);
    if (sch_running) {
        pthread_mutex_unlock(&sch_mu);
        return;
    }
    __atomic_store_n(&sch_stop, 0, __ATOMIC_RELEASE);
    pthread_mutex_lock(&dev_mu);
    dev.t_phys = -1.0;                       /* the plant starts now */
    pthread_mutex_unlock(&dev_mu);
    if (pthread_create(&sch_thread, NULL, scheduler_main, NULL) != 0) {
        pthread_mutex_unlock(&sch_mu);
        push_error(HD_TIMER_ERROR, errno, HD_INVALID_HANDLE);
        return;
    }
    sch_running = 1;
    pthread_mutex_unlock(&sch_mu);
}

void hdStopScheduler(void)
{
    pthread_mutex_lock(&sch_mu);
    if (!sch_running) {
        pthread_mutex_unlock(&sch_mu);
        return;
    }
    if (pthread_equal(pthread_self(), sch_thread)) {  /* from a callback: not allowed */
        pthread_mutex_unlock(&sch_mu);
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
        return;
    }
    __atomic_store_n(&sch_stop, 1, __ATOMIC_RELEASE);
    pthread_t th = sch_thread;
    pthread_mutex_unlock(&sch_mu);
    pthread_join(th, NULL);
    pthread_mutex_lock(&sch_mu);
    sch_running = 0;
    for (int i = 0; i < MAX_CB; i++) {
        if (entries[i].active && entries[i].sync)
            entries[i].done = 1;             /* release waiting callers */
        else
            entries[i].active = 0;
    }
    pthread_cond_broadcast(&sch_cv);
    pthread_mutex_unlock(&sch_mu);
}

static int add_entry_locked(HDSchedulerCallback cb, void *data, HDushort prio, int sync)
{
    for (int i = 0; i < MAX_CB; i++) {
        if (!entries[i].active) {
            entries[i].handle = next_handle++;
            entries[i].cb = cb;
            entries[i].data = data;
            entries[i].prio = prio;
            entries[i].sync = sync;
            entries[i].done = 0;
            entries[i].active = 1;
            return i;
        }
    }
    return -1;
}

HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort prio)
{
    if (!cb) {
        push_error(HD_INVALID_VALUE, 0, HD_INVALID_HANDLE);
        return 0;
    }
    pthread_mutex_lock(&sch_mu);
    int i = add_entry_locked(cb, data, prio, 0);
    HDSchedulerHandle h = i >= 0 ? entries[i].handle : 0;
    pthread_mutex_unlock(&sch_mu);
    if (i < 0)
        push_error(HD_SCHEDULER_FULL, 0, HD_INVALID_HANDLE);
    return h;
}

void hdScheduleSynchronous(HDSchedulerCallback cb, void *data, HDushort prio)
{
    if (!cb) {
        push_error(HD_INVALID_VALUE, 0, HD_INVALID_HANDLE);
        return;
    }
    pthread_mutex_lock(&sch_mu);
    if (!sch_running || in_scheduler_thread()) {
        /* no scheduler (or called from a callback): run in the caller */
        pthread_mutex_unlock(&sch_mu);
        while (cb(data) != HD_CALLBACK_DONE) {
            struct timespec ts = {0, 1000000L};
            nanosleep(&ts, NULL);
        }
        return;
    }
    int i = add_entry_locked(cb, data, prio, 1);
    if (i < 0) {
        pthread_mutex_unlock(&sch_mu);
        push_error(HD_SCHEDULER_FULL, 0, HD_INVALID_HANDLE);
        return;
    }
    HDSchedulerHandle h = entries[i].handle;
    while (!(entries[i].handle == h && entries[i].done))
        pthread_cond_wait(&sch_cv, &sch_mu);
    entries[i].active = 0;
    entries[i].done = 0;
    pthread_mutex_unlock(&sch_mu);
}

void hdUnschedule(HDSchedulerHandle h)
{
    pthread_mutex_lock(&sch_mu);
    for (int i = 0; i < MAX_CB; i++)
        if (entries[i].active && !entries[i].sync && entries[i].handle == h)
            entries[i].active = 0;
    if (!in_scheduler_thread())
        while (running_handle == h && h != 0)
            pthread_cond_wait(&sch_cv, &sch_mu);
    pthread_mutex_unlock(&sch_mu);
}

/* ------------------------------------------------------- stand-in controls */
void hdStandinInjectError(HDerror code, int after_ticks)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (!schedule_locked(INJ_ERROR, code, 0, 0.0, after_ticks))
        raise_injected_locked(code);         /* queue full: now */
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinInjectNonFinite(int joint, double value, int after_ticks)
{
    if (isfinite(value) || joint < 0 || joint > 3) {
        push_error(HD_INVALID_VALUE, 0, HD_INVALID_HANDLE);
        return;
    }
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    int mask = joint == 0 ? 7 : 1 << (joint - 1);
    if (!schedule_locked(INJ_NONFINITE, 0, mask, value, after_ticks))
        activate_nonfinite_locked(mask, value);
    pthread_mutex_unlock(&dev_mu);
}

int hdStandinInjectSpec(const char *spec)
{
    if (!spec) {
        snprintf(spec_error, sizeof spec_error, "no spec (NULL)");
        return -1;
    }
    InjectItem items[MAX_INJECT];
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    int n = parse_spec(spec, items, free_inject_slots_locked());
    if (n > 0)
        schedule_items_locked(items, n);
    pthread_mutex_unlock(&dev_mu);
    return n;
}

const char *hdStandinSpecError(void)
{
    return spec_error;
}

int hdStandinWriteReport(const char *path)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    int ok = write_report_locked(path, "hdStandinWriteReport");
    pthread_mutex_unlock(&dev_mu);
    return ok;
}

void hdStandinSetJoints(const double *q3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    for (int j = 0; j < 3; j++) {
        dev.q[j] = q3[j];
        dev.qd[j] = 0.0;
    }
    memcpy(dev.frame_q, dev.q, sizeof dev.q);
    memcpy(dev.frame_qd, dev.qd, sizeof dev.qd);
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinGetJoints(double *q3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    memcpy(q3, dev.q, sizeof dev.q);
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinGetOutput(double *tau3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    motor_torque_locked(tau3);
    pthread_mutex_unlock(&dev_mu);
}

unsigned long long hdStandinGetLastFrame(double *force3_N, double *torque3_mNm)
{
    pthread_mutex_lock(&dev_mu);
    if (force3_N)
        memcpy(force3_N, dev.last_force, sizeof dev.last_force);
    if (torque3_mNm)
        memcpy(torque3_mNm, dev.last_torque_mNm, sizeof dev.last_torque_mNm);
    unsigned long long n = dev.frames;
    pthread_mutex_unlock(&dev_mu);
    return n;
}

void hdStandinSetBadName(const char *name, HDerror code)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (name) {
        strncpy(dev.bad_name, name, sizeof dev.bad_name - 1);
        dev.bad_name[sizeof dev.bad_name - 1] = '\0';
    } else {
        dev.bad_name[0] = '\0';
    }
    dev.bad_code = code;
    pthread_mutex_unlock(&dev_mu);
}

static int valid_model(const double *th, const double *geo)
{
    for (int i = 0; i < 9; i++)
        if (!isfinite(th[i]))
            return 0;
    for (int i = 0; i < 4; i++)
        if (!isfinite(geo[i]))
            return 0;
    /* M positive definite: a1, a2, a4 > 0 and a3^2 < 4 a2 a4 (M11's quadratic
     * form in (c2, s3) and the 2x2 block); no negative friction */
    if (!(th[0] > 0.0 && th[1] > 0.0 && th[3] > 0.0 && th[2] * th[2] < 4.0 * th[1] * th[3]))
        return 0;
    if (!(th[6] >= 0.0 && th[7] >= 0.0 && th[8] >= 0.0))
        return 0;
    return geo[0] > 0.0 && geo[1] > 0.0;
}

int hdStandinSetModel(const double *th9, const double *geo4)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    double th[9], geo[4];
    memcpy(th, th9 ? th9 : dev.th, sizeof th);
    memcpy(geo, geo4 ? geo4 : dev.geo, sizeof geo);
    int ok = valid_model(th, geo);
    if (ok) {
        memcpy(dev.th, th, sizeof th);
        memcpy(dev.geo, geo, sizeof geo);
    }
    pthread_mutex_unlock(&dev_mu);
    return ok;
}

void hdStandinGetModel(double *th9, double *geo4)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (th9)
        memcpy(th9, dev.th, sizeof dev.th);
    if (geo4)
        memcpy(geo4, dev.geo, sizeof dev.geo);
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinSetParams(const double *inertia3, const double *damping3, double g2, double g3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (inertia3 || !isfinite(g2) || !isfinite(g3)) {
        /* the inertia is touch3's M(q): set a1..a4 with hdStandinSetModel */
        pthread_mutex_unlock(&dev_mu);
        push_error(HD_INVALID_VALUE, 0, HD_INVALID_HANDLE);
        return;
    }
    for (int j = 0; j < 3; j++)
        if (damping3 && damping3[j] >= 0.0)
            dev.th[6 + j] = damping3[j];
    dev.th[4] = g2;
    dev.th[5] = g3;
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinGetOutputState(double *q3, double *tau3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (q3)
        memcpy(q3, dev.out_q, sizeof dev.out_q);
    if (tau3)
        motor_torque_locked(tau3);
    pthread_mutex_unlock(&dev_mu);
}

int hdStandinAdvance(double dt_s)
{
    pthread_mutex_lock(&sch_mu);
    int running = sch_running;
    pthread_mutex_unlock(&sch_mu);
    if (running || !(dt_s > 0.0) || !(dt_s <= 10.0))
        return 0;
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    advance_locked(dt_s);
    pthread_mutex_unlock(&dev_mu);
    return 1;
}

void hdStandinSetMaxForce(double nominal, double continuous)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    dev.max_force = nominal;
    dev.max_cont_force = continuous;
    pthread_mutex_unlock(&dev_mu);
}

unsigned long long hdStandinTicks(void)
{
    pthread_mutex_lock(&sch_mu);
    unsigned long long t = ticks;
    pthread_mutex_unlock(&sch_mu);
    return t;
}

int hdStandinSchedulerRunning(void)
{
    pthread_mutex_lock(&sch_mu);
    int r = sch_running;
    pthread_mutex_unlock(&sch_mu);
    return r;
}

int hdStandinIsInitialized(void)
{
    pthread_mutex_lock(&dev_mu);
    int r = dev.initialized;
    pthread_mutex_unlock(&dev_mu);
    return r;
}

int hdStandinReset(void)
{
    pthread_mutex_lock(&dev_mu);
    if (dev.initialized) {
        pthread_mutex_unlock(&dev_mu);
        return 0;
    }
    set_defaults_locked();
    pthread_mutex_unlock(&dev_mu);
    pthread_mutex_lock(&err_mu);
    err_top = 0;
    pthread_mutex_unlock(&err_mu);
    return 1;
}
