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
 *   nothing commits zero.  Force and joint torque add: tau = J(q)^T F +
 *   tau_joint.  The motors output only if hdEnable(HD_FORCE_OUTPUT) was
 *   called (off after hdInitDevice).
 * - Force limit: at commit, |F| > HD_NOMINAL_MAX_FORCE, or any
 *   |tau_joint| > HD_NOMINAL_MAX_FORCE * 0.135 m, raises
 *   HD_EXCEEDED_MAX_FORCE and that frame outputs zero (relative tolerance
 *   1e-6).
 * - Units: joint angles rad; position mm; velocity mm/s; force N; joint
 *   torque mN m (HD_CURRENT_JOINT_TORQUE, the driver-code convention).
 *
 * The simulated Touch (no identified parameters exist; these are of the
 * right order, see notes/openhaptics.md)
 * ----------------------------------------------------------------------
 *   M qdd + D qd + G(q) = tau + tau_stops
 *   M = diag(1e-3, 1e-3, 1e-3) kg m^2, D = diag(5e-3) N m s/rad,
 *   G = (0, g2 cos q2, g3 sin q3), g2 = 0.1 N m, g3 = 0 by default
 *   (gravity on joint 2 only; settable with hdStandinSetParams),
 *   joint stops as stiff spring-dampers (2 N m/rad, 0.02 N m s/rad) at
 *   waist +-0.98, shoulder 0..1.75, elbow -0.81..1.25 rad.
 *   Semi-implicit Euler, substeps <= 1 ms, at most 100 ms per tick.
 *   Forward kinematics (OpenHaptics' absolute elbow angle), metres:
 *     x = -sin q1 (l1 cos q2 + l2 sin q3)
 *     y = l4 + cos q1 (l1 cos q2 + l2 sin q3)
 *     z = l3 - l2 cos q3 + l1 sin q2,   l1 = l2 = 0.135, l3 = 0.025, l4 = 0.17
 *   HD_CURRENT_POSITION reports 1000 * (x, y, z) mm.
 */
#define _GNU_SOURCE
#include "hd_standin.h"

#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define L1 0.135
#define L2 0.135
#define L3 0.025
#define L4 0.17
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

/* ------------------------------------------------------------------ device */
typedef struct {
    /* configuration */
    double inertia[3], damping[3], g2, g3;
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
    double last_force[3], last_torque_mNm[3];  /* last committed frame (kept after disable) */
    unsigned long long frames;        /* frames committed since load */
    HDerror fault;                    /* latched device-level fault, 0 = none */
    struct { HDerror code; long countdown; int used; } inject[MAX_INJECT];
} Device;

static pthread_mutex_t dev_mu = PTHREAD_MUTEX_INITIALIZER;
static Device dev;
static int dev_defaults_done = 0;

static const double Q_LO[3] = {-0.98, 0.0, -0.81};
static const double Q_HI[3] = {0.98, 1.75, 1.25};
static const double K_STOP = 2.0, C_STOP = 0.02;

static void set_defaults_locked(void)
{
    for (int j = 0; j < 3; j++) {
        dev.inertia[j] = 1.0e-3;
        dev.damping[j] = 5.0e-3;
    }
    dev.g2 = 0.1;
    dev.g3 = 0.0;
    dev.max_force = 3.3;
    dev.max_cont_force = 0.88;
    strcpy(dev.bad_name, "Bad Device");
    dev.bad_code = HD_DEVICE_FAULT;
    dev.q[0] = 0.0; dev.q[1] = 0.6; dev.q[2] = 0.2;
    dev.qd[0] = dev.qd[1] = dev.qd[2] = 0.0;
    dev.t_phys = -1.0;
    memset(dev.inject, 0, sizeof dev.inject);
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

static void fk(const double *q, double *x)
{
    double r = L1 * cos(q[1]) + L2 * sin(q[2]);
    x[0] = -sin(q[0]) * r;
    x[1] = L4 + cos(q[0]) * r;
    x[2] = L3 - L2 * cos(q[2]) + L1 * sin(q[1]);
}

/* J[i][j] = dx_i / dq_j */
static void jacobian(const double *q, double J[3][3])
{
    double s1 = sin(q[0]), c1 = cos(q[0]);
    double s2 = sin(q[1]), c2 = cos(q[1]);
    double s3 = sin(q[2]), c3 = cos(q[2]);
    double r = L1 * c2 + L2 * s3;
    J[0][0] = -c1 * r; J[0][1] = s1 * L1 * s2;  J[0][2] = -s1 * L2 * c3;
    J[1][0] = -s1 * r; J[1][1] = -c1 * L1 * s2; J[1][2] = c1 * L2 * c3;
    J[2][0] = 0.0;     J[2][1] = L1 * c2;       J[2][2] = L2 * s3;
}

static int output_on_locked(void)
{
    return dev.initialized && dev.force_enabled && !dev.fault;
}

/* joint torque the motors apply at q (N m) */
static void motor_torque_locked(const double *q, double *tau)
{
    tau[0] = tau[1] = tau[2] = 0.0;
    if (!output_on_locked())
        return;
    double J[3][3];
    jacobian(q, J);
    for (int j = 0; j < 3; j++) {
        double s = 0.0;
        for (int i = 0; i < 3; i++)
            s += J[i][j] * dev.force[i];
        tau[j] = s + 1e-3 * dev.torque_mNm[j];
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
    int n = (int)ceil(dt / 1e-3 - 1e-9);
    if (n < 1)
        n = 1;
    double h = dt / n;
    for (int k = 0; k < n; k++) {
        double tau[3];
        motor_torque_locked(dev.q, tau);
        double G[3] = {0.0, dev.g2 * cos(dev.q[1]), dev.g3 * sin(dev.q[2])};
        for (int j = 0; j < 3; j++) {
            double ts = 0.0;
            if (dev.q[j] < Q_LO[j])
                ts = K_STOP * (Q_LO[j] - dev.q[j]) - C_STOP * dev.qd[j];
            else if (dev.q[j] > Q_HI[j])
                ts = K_STOP * (Q_HI[j] - dev.q[j]) - C_STOP * dev.qd[j];
            double qdd = (tau[j] + ts - dev.damping[j] * dev.qd[j] - G[j]) / dev.inertia[j];
            dev.qd[j] += h * qdd;
            dev.q[j] += h * dev.qd[j];
        }
    }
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
        dev.force[j] = dev.torque_mNm[j] = 0.0;
}

static void raise_injected_locked(HDerror code)
{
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
    for (int i = 0; i < MAX_INJECT; i++) {
        if (!dev.inject[i].used)
            continue;
        if (--dev.inject[i].countdown <= 0) {
            dev.inject[i].used = 0;
            raise_injected_locked(dev.inject[i].code);
        }
    }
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
    dev.initialized = 1;
    dev.current = 1;
    dev.force_enabled = 0;
    dev.fault = 0;
    dev.frame_depth = 0;
    zero_command_locked();
    memcpy(dev.frame_q, dev.q, sizeof dev.q);
    memcpy(dev.frame_qd, dev.qd, sizeof dev.qd);
    pthread_mutex_unlock(&dev_mu);
    return DEV_HANDLE;
}

void hdDisableDevice(HHD h)
{
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h)) {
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
            if (dev.fault) {
                zero_command_locked();
                push_error(dev.fault, -(int)dev.fault, h);
            } else {
                double fn = sqrt(dev.pend_force[0] * dev.pend_force[0] +
                                 dev.pend_force[1] * dev.pend_force[1] +
                                 dev.pend_force[2] * dev.pend_force[2]);
                double tmax_mNm = 1e3 * dev.max_force * L1;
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
    if (after_ticks <= 0) {
        raise_injected_locked(code);
    } else {
        int placed = 0;
        for (int i = 0; i < MAX_INJECT && !placed; i++) {
            if (!dev.inject[i].used) {
                dev.inject[i].used = 1;
                dev.inject[i].code = code;
                dev.inject[i].countdown = after_ticks;
                placed = 1;
            }
        }
        if (!placed)
            raise_injected_locked(code);
    }
    pthread_mutex_unlock(&dev_mu);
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
    motor_torque_locked(dev.q, tau3);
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

void hdStandinSetParams(const double *inertia3, const double *damping3, double g2, double g3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    for (int j = 0; j < 3; j++) {
        if (inertia3 && inertia3[j] > 0.0)
            dev.inertia[j] = inertia3[j];
        if (damping3 && damping3[j] >= 0.0)
            dev.damping[j] = damping3[j];
    }
    dev.g2 = g2;
    dev.g3 = g3;
    pthread_mutex_unlock(&dev_mu);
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
