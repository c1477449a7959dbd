/*
 * hd_servo.c -- the Touch's servo callback in native code: it never waits for Python.
 *
 * Build: gcc -shared -fPIC -O2 -pthread hd_servo.c -o libelsync_servo.so (devices/hdbuild.py,
 * cached by source hash).  It does not link against libHD: devices/touch.py hands it the
 * addresses of the HD functions of whatever library it loaded (libHD.so or the stand-in), so
 * one build serves both.
 *
 * Why native: a Python servo callback takes the GIL every frame; measured against the
 * stand-in, a spinning Python thread then delayed it by up to one switch interval (servo gaps
 * p99 5.8 ms, max 16 ms).  On a Touch a servo loop that stalls trips the hardware's watchdog
 * (ErrorHandling.c in the OpenHaptics examples, danepowell/openhaptics
 * usr/share/3DTouch/examples/HD/console/ErrorHandling/ErrorHandling.c: "the hardware typically
 * has support for a watchdog that ensures that the device is being updated at regular
 * intervals").  This callback takes no lock and makes no call that can block.
 *
 * Exchange with the Python loop (single producer / single consumer, lock-free):
 *   sample   seqlock, written by the servo thread once per frame: frame count, CLOCK_MONOTONIC
 *            time of the frame (ns), hdGetSchedulerTimeStamp of the previous frame (s since the
 *            start of that frame, its duty cycle), joint angles, gimbal angles, position (SI).
 *   command  seqlock, written by the loop: the command (device units), the loop tick that
 *            wrote it and the CLOCK_MONOTONIC time of the write.
 *   frame32  a futex word bumped every frame, so the loop can sleep until the next frame.
 *   events   a ring of what happened (stale commands, warm motors, errors), read by the loop.
 *
 * Per frame: drain hdGetError (what is on the stack before this callback's first call was not caused by it:
 * the device's and the scheduler's errors are handled by class, an application-thread call's error is handed
 * back to the application -- there is one error stack for all threads) -> hdBeginFrame -> get joint angles,
 * gimbal angles, position -> publish the sample and wake the loop -> choose the output -> hdSetDoublev(command)
 * -> hdEndFrame -> drain hdGetError and act on each error by class.  One frame per tick: the vendor allows one
 * per device per scheduler tick (OpenHaptics_Ref.pdf, hdBeginFrame), so nothing else of ours opens a frame
 * while this callback is scheduled.  The output is zero whenever
 *   - the loop's command is older than command_timeout (the device-side watchdog: the loop
 *     stalled; counted as stale frames, resumes by itself on a fresh command),
 *   - the motors are warm (HD_WARM_MOTORS: forces off until the device stops reporting it for
 *     warm_clear; ErrorHandling.c turns forces off "till motors cool down" and back on once no
 *     error is reported),
 *   - the previous frame reported a force or velocity error (hduIsForceError class,
 *     usr/include/HDU/hduError.h: "a force error related to haptic rendering"; ErrorHandling.c:
 *     "Device errors are typically recovered automatically by HDAPI"),
 *   - a device fault was reported within device_fault_hold (the hardware watchdog cut the forces;
 *     ErrorHandling.c: "Forces should stop momentarily then reappear"),
 *   - a fault is latched.
 * After a force or velocity error the output comes back from zero to the command linearly over
 * force_error_ramp_ns (50 ms by default), as the amplifiers "toggle and then ramp" (OpenHaptics_ProgGuide.pdf).
 * The first SIGINT or SIGTERM sets stop_req (elsync_servo_arm_signals), so the output is zero from the next
 * frame whatever the Python loop is doing.
 * A fault latches on a scheduler-class error (hduIsSchedulerError: "a communication, timing or
 * general scheduler error that would prevent proper operation of the servo loop"; ErrorHandling.c
 * quits on it), on device faults reported for longer than device_fault_clear, on
 * force_error_limit force/velocity errors within force_error_window while the loop commands (before
 * its first command the output is zero anyway: a fast hand is no reason to stop), on any other HD error
 * (a function or frame error: our calls are wrong), and on a non-finite reading.  Latched, the
 * callback keeps running and commands zero every frame until the loop unschedules it.
 */
#define _GNU_SOURCE
#include <linux/futex.h>
#include <math.h>
#include <signal.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDerror;
typedef struct { HDerror errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

/* hdDefines.h (OpenHaptics 3.x) */
#define HD_CALLBACK_DONE 0u
#define HD_CALLBACK_CONTINUE 1u
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_JOINT_ANGLES 0x2100
#define HD_CURRENT_GIMBAL_ANGLES 0x2150
#define HD_WARM_MOTORS 0x0200
#define HD_EXCEEDED_MAX_FORCE 0x0201
#define HD_EXCEEDED_MAX_FORCE_IMPULSE 0x0202
#define HD_EXCEEDED_MAX_VELOCITY 0x0203
#define HD_FORCE_ERROR 0x0204
#define HD_DEVICE_FAULT 0x0300
#define HD_COMM_ERROR 0x0302
#define HD_COMM_CONFIG_ERROR 0x0303
#define HD_TIMER_ERROR 0x0304
#define HD_INVALID_PRIORITY 0x0500
#define HD_SCHEDULER_FULL 0x0501
#define HD_CALIBRATION_NEEDS_UPDATE 0x5001

/* this package's codes (devices/base.py) */
#define DEV_NONFINITE_STATE 0x1004

/* event kinds (devices/touch.py mirrors them) */
enum {
    EV_STALE_BEGIN = 1, EV_STALE_END = 2, EV_WARM_BEGIN = 3, EV_WARM_END = 4,
    EV_FORCE_ERROR = 5, EV_DEVICE_FAULT = 6, EV_DEVICE_FAULT_END = 7, EV_FAULT = 8, EV_HD_ERROR = 9,
};

typedef struct {
    void (*begin_frame)(HHD);
    void (*end_frame)(HHD);
    void (*get_doublev)(HDenum, double *);
    void (*set_doublev)(HDenum, const double *);
    HDErrorInfo (*get_error)(void);
    double (*scheduler_time_stamp)(void);       /* may be NULL */
    HDenum (*check_calibration)(void);          /* may be NULL */
    void (*update_calibration)(HDenum);         /* may be NULL */
} HdApi;

typedef struct {
    uint32_t kind, code;
    uint64_t frame;
    int64_t t_ns;
    int64_t value;      /* stale/warm/device-fault end: duration in frames; else 0 */
    int64_t value_ns;   /* ... and in ns */
} Event;

#define N_EVENTS 1024
#define N_APP_ERRORS 64
#define N_CODES 32
#define MAX_FORCE_ERRORS 64
#define N_PERIOD_BINS 2001
#define PERIOD_BIN_NS 10000
#define N_DUTY_BINS 1001

typedef struct {
    /* configuration (set before the callback is scheduled) */
    HdApi api;
    HHD handle;
    HDenum pos_enum, cmd_enum;
    double in_scale_pos;           /* SI per HD unit of the position (mm -> m) */
    int read_gimbal;
    int64_t command_timeout_ns, warm_clear_ns, device_fault_hold_ns, device_fault_clear_ns;
    int64_t force_error_window_ns;
    int force_error_limit;
    int64_t force_error_ramp_ns;   /* after a force/velocity error, the output ramps back over this */

    /* sample (servo -> loop) */
    uint32_t seq;
    uint64_t s_frame;
    int64_t s_t_ns;
    double s_sched_ts, s_q[3], s_gimbal[3], s_pos[3];
    uint32_t frame32;              /* futex word */
    uint32_t waiters;

    /* command (loop -> servo) */
    uint32_t cseq;
    double c_cmd[3];               /* device units (mN m or N), already clamped */
    int64_t c_tick, c_ns;          /* c_ns < 0: none yet */
    uint32_t stop_req;

    /* servo-owned state */
    uint64_t frames;
    int stale, warm, fault_hold;
    uint64_t stale_since_frame, warm_since_frame, dfault_since_frame;
    int64_t stale_since_ns, warm_last_ns, warm_since_ns, dfault_first_ns, dfault_last_ns;
    int zero_next;
    int64_t ramp_since_ns;         /* < 0: no ramp; else the time of the first frame output after the error */
    int ramp_pending;              /* an error zeroed a frame: the next output frame starts a ramp */
    int64_t force_err_ns[MAX_FORCE_ERRORS];
    int force_err_head;
    double last_sched_ts;
    double out[3];

    /* counters (servo writes, loop reads; 64-bit aligned loads are atomic on x86-64/aarch64) */
    uint64_t n_stale, n_warm, n_force_zero, n_dfault_zero, n_fault_zero, n_events_dropped, n_ramp;
    uint32_t code_seen[N_CODES];
    uint64_t code_count[N_CODES];
    uint32_t fault_code;           /* latched fault, 0 = none */
    int32_t fault_internal;

    /* frame periods: histogram in 10 us bins (the last bin: >= 20 ms), and the longest */
    int64_t prev_frame_ns;
    uint64_t period_hist[N_PERIOD_BINS];
    int64_t period_max_ns;
    /* the callback's duty: hdGetSchedulerTimeStamp at the end of its work (s since the start of the
     * tick), in 1 us bins (the last: >= 1 ms); shows that the callback itself never waits */
    uint64_t duty_hist[N_DUTY_BINS];
    double duty_max_s;

    /* events ring */
    uint32_t ev_head, ev_tail;     /* head: servo writes; tail: loop reads */
    Event ev[N_EVENTS];

    /* errors the callback popped that its own calls did not cause (found on the stack before its frame):
     * the application thread's, handed back to it (TouchDevice._check) instead of latching the servo */
    uint32_t app_head, app_tail;
    HDErrorInfo app_err[N_APP_ERRORS];
    uint64_t n_app_dropped;
    /* ... and the other way: device-class errors the application thread popped, handled here */
    uint32_t hand_head, hand_tail;
    HDErrorInfo hand_err[N_APP_ERRORS];
} Servo;

static int64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void push_event(Servo *s, uint32_t kind, uint32_t code, int64_t t_ns, int64_t value, int64_t value_ns)
{
    uint32_t head = s->ev_head;
    uint32_t tail = __atomic_load_n(&s->ev_tail, __ATOMIC_ACQUIRE);
    if (head - tail >= N_EVENTS) {
        s->n_events_dropped++;
        return;
    }
    Event *e = &s->ev[head % N_EVENTS];
    e->kind = kind;
    e->code = code;
    e->frame = s->frames;
    e->t_ns = t_ns;
    e->value = value;
    e->value_ns = value_ns;
    __atomic_store_n(&s->ev_head, head + 1, __ATOMIC_RELEASE);
}

static void count_code(Servo *s, uint32_t code)
{
    for (int i = 0; i < N_CODES; i++) {
        if (s->code_seen[i] == code) {
            __atomic_add_fetch(&s->code_count[i], 1, __ATOMIC_RELAXED);
            return;
        }
        if (s->code_seen[i] == 0) {
            s->code_seen[i] = code;
            __atomic_store_n(&s->code_count[i], 1, __ATOMIC_RELEASE);
            return;
        }
    }
}

static void latch(Servo *s, uint32_t code, int32_t internal, int64_t t_ns)
{
    if (__atomic_load_n(&s->fault_code, __ATOMIC_ACQUIRE))
        return;
    s->fault_internal = internal;
    __atomic_store_n(&s->fault_code, code, __ATOMIC_RELEASE);
    push_event(s, EV_FAULT, code, t_ns, 0, 0);
}

/* hduIsSchedulerError (usr/include/HDU/hduError.h): communication, timing or scheduler errors */
static int is_scheduler_error(uint32_t c)
{
    return c == HD_COMM_ERROR || c == HD_COMM_CONFIG_ERROR || c == HD_TIMER_ERROR ||
           c == HD_INVALID_PRIORITY || c == HD_SCHEDULER_FULL;
}

/* hduIsForceError without HD_WARM_MOTORS, which has its own handling */
static int is_force_error(uint32_t c)
{
    return c == HD_EXCEEDED_MAX_FORCE || c == HD_EXCEEDED_MAX_FORCE_IMPULSE ||
           c == HD_EXCEEDED_MAX_VELOCITY || c == HD_FORCE_ERROR;
}

/* The errors the device and the scheduler raise by themselves (hduIsForceError, hduIsSchedulerError, warm motors,
 * device fault): handled here whoever pops them.  The rest (function, frame, licence errors) are caused by a call. */
static int is_device_class(uint32_t c)
{
    return c == HD_WARM_MOTORS || is_force_error(c) || c == HD_DEVICE_FAULT || is_scheduler_error(c);
}

/* an error the application thread's call caused, popped here: hand it back (single producer: this thread) */
static void push_app_error(Servo *s, HDErrorInfo e)
{
    uint32_t head = s->app_head;
    if (head - __atomic_load_n(&s->app_tail, __ATOMIC_ACQUIRE) >= N_APP_ERRORS) {
        s->n_app_dropped++;
        return;
    }
    s->app_err[head % N_APP_ERRORS] = e;
    __atomic_store_n(&s->app_head, head + 1, __ATOMIC_RELEASE);
}

static void on_error(Servo *s, HDErrorInfo e, int64_t now)
{
    uint32_t c = e.errorCode;
    count_code(s, c);
    if (c == HD_WARM_MOTORS) {
        if (!s->warm) {
            s->warm = 1;
            s->warm_since_frame = s->frames;
            s->warm_since_ns = now;
            push_event(s, EV_WARM_BEGIN, c, now, 0, 0);
        }
        s->warm_last_ns = now;
    } else if (is_force_error(c)) {
        s->zero_next = 1;   /* and the output ramps back from that frame (force_error_ramp_ns) */
        push_event(s, EV_FORCE_ERROR, c, now, 0, 0);
        if (__atomic_load_n(&s->c_ns, __ATOMIC_RELAXED) < 0)
            return;   /* no command yet (the loop has not started): the user moved it, nothing to stop */
        s->force_err_ns[s->force_err_head] = now;
        s->force_err_head = (s->force_err_head + 1) % s->force_error_limit;
        /* the oldest of the last K errors (the slot about to be overwritten) */
        int64_t oldest = s->force_err_ns[s->force_err_head];
        if (oldest > 0 && now - oldest <= s->force_error_window_ns)
            latch(s, c, e.internalErrorCode, now);
    } else if (c == HD_DEVICE_FAULT) {
        if (!s->fault_hold) {
            s->fault_hold = 1;
            s->dfault_first_ns = now;
            s->dfault_since_frame = s->frames;
            push_event(s, EV_DEVICE_FAULT, c, now, 0, 0);
        }
        s->dfault_last_ns = now;
        if (now - s->dfault_first_ns > s->device_fault_clear_ns)
            latch(s, c, e.internalErrorCode, now);   /* a device fault that does not clear */
    } else if (is_scheduler_error(c)) {
        latch(s, c, e.internalErrorCode, now);
    } else {
        push_event(s, EV_HD_ERROR, c, now, 0, 0);
        latch(s, c, e.internalErrorCode, now);
    }
}

static int finite3(const double *v)
{
    return isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]);
}

/* the loop's command, if a consistent copy is had within a few tries (else: none this frame) */
static int read_command(Servo *s, double *cmd, int64_t *c_ns)
{
    for (int tries = 0; tries < 4; tries++) {
        uint32_t a = __atomic_load_n(&s->cseq, __ATOMIC_ACQUIRE);
        if (a & 1u)
            continue;
        cmd[0] = s->c_cmd[0];
        cmd[1] = s->c_cmd[1];
        cmd[2] = s->c_cmd[2];
        *c_ns = s->c_ns;
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        if (__atomic_load_n(&s->cseq, __ATOMIC_RELAXED) == a)
            return 1;
    }
    return 0;
}

unsigned int elsync_servo_callback(void *data)
{
    Servo *s = (Servo *)data;
    const HdApi *hd = &s->api;
    int64_t now = mono_ns();
    double q[3] = {0, 0, 0}, g[3] = {0, 0, 0}, x[3] = {0, 0, 0};

    if (s->prev_frame_ns > 0) {
        int64_t p = now - s->prev_frame_ns;
        int64_t b = p / PERIOD_BIN_NS;
        s->period_hist[b < 0 ? 0 : b >= N_PERIOD_BINS ? N_PERIOD_BINS - 1 : b]++;
        if (p > s->period_max_ns)
            s->period_max_ns = p;
    }
    s->prev_frame_ns = now;

    /* One error stack for all threads (OpenHaptics_ProgGuide.pdf, "Error Handling": "There is only one error
     * stack, so errors that occur in the scheduler thread will appear when queried by the application").
     * What is on it before this callback's first call was not caused by this callback: the device's and the
     * scheduler's errors are handled here by class; an application-thread call's error goes back to the
     * application (elsync_servo_pop_app_error), where it is reported, and never latches the servo. */
    for (;;) {
        uint32_t t = s->hand_tail;
        if (t == __atomic_load_n(&s->hand_head, __ATOMIC_ACQUIRE))
            break;
        HDErrorInfo e = s->hand_err[t % N_APP_ERRORS];
        __atomic_store_n(&s->hand_tail, t + 1, __ATOMIC_RELEASE);
        on_error(s, e, now);
    }
    for (int i = 0; i < 16; i++) {
        HDErrorInfo e = hd->get_error();
        if (e.errorCode == 0)
            break;
        if (is_device_class(e.errorCode)) {
            on_error(s, e, now);
        } else {
            count_code(s, e.errorCode);
            push_app_error(s, e);
        }
    }

    hd->begin_frame(s->handle);
    hd->get_doublev(HD_CURRENT_JOINT_ANGLES, q);
    if (s->read_gimbal)
        hd->get_doublev(HD_CURRENT_GIMBAL_ANGLES, g);
    hd->get_doublev(HD_CURRENT_POSITION, x);
    s->frames++;

    if (!finite3(q) || !finite3(x)) {
        latch(s, DEV_NONFINITE_STATE, 0, now);   /* never publish a non-finite sample */
    } else {
        uint32_t q0 = s->seq;
        __atomic_store_n(&s->seq, q0 + 1, __ATOMIC_RELAXED);
        __atomic_thread_fence(__ATOMIC_RELEASE);
        s->s_frame = s->frames;
        s->s_t_ns = now;
        s->s_sched_ts = s->last_sched_ts;
        for (int j = 0; j < 3; j++) {
            s->s_q[j] = q[j];
            s->s_gimbal[j] = g[j];
            s->s_pos[j] = x[j] * s->in_scale_pos;
        }
        __atomic_store_n(&s->seq, q0 + 2, __ATOMIC_RELEASE);
    }
    __atomic_add_fetch(&s->frame32, 1, __ATOMIC_RELEASE);
    if (__atomic_load_n(&s->waiters, __ATOMIC_ACQUIRE))
        syscall(SYS_futex, &s->frame32, FUTEX_WAKE_PRIVATE, 0x7fffffff, NULL, NULL, 0);

    /* choose this frame's output */
    double cmd[3];
    int64_t c_ns = -1;
    int have = read_command(s, cmd, &c_ns);
    int fresh = have && c_ns >= 0 && now - c_ns <= s->command_timeout_ns;
    if (s->warm && now - s->warm_last_ns > s->warm_clear_ns) {
        s->warm = 0;
        push_event(s, EV_WARM_END, HD_WARM_MOTORS, now, (int64_t)(s->frames - s->warm_since_frame),
                   now - s->warm_since_ns);
    }
    if (s->fault_hold && now - s->dfault_last_ns > s->device_fault_hold_ns) {
        s->fault_hold = 0;
        push_event(s, EV_DEVICE_FAULT_END, HD_DEVICE_FAULT, now,
                   (int64_t)(s->frames - s->dfault_since_frame), now - s->dfault_first_ns);
    }
    if (s->zero_next && s->force_error_ramp_ns > 0)
        s->ramp_since_ns = now;   /* this frame is zeroed; the output comes back from 0 to 1 from here */
    int zero = 1;
    if (__atomic_load_n(&s->fault_code, __ATOMIC_ACQUIRE) || __atomic_load_n(&s->stop_req, __ATOMIC_ACQUIRE)) {
        s->n_fault_zero++;
    } else if (!fresh) {
        if (c_ns >= 0) {   /* before the first command nothing is stale: the output is just zero */
            if (!s->stale) {
                s->stale = 1;
                s->stale_since_frame = s->frames;
                s->stale_since_ns = now;
                push_event(s, EV_STALE_BEGIN, 0, now, 0, 0);
            }
            s->n_stale++;
        }
    } else {
        if (s->stale) {
            s->stale = 0;
            push_event(s, EV_STALE_END, 0, now, (int64_t)(s->frames - s->stale_since_frame),
                       now - s->stale_since_ns);
        }
        if (s->warm)
            s->n_warm++;
        else if (s->zero_next)
            s->n_force_zero++;
        else if (s->fault_hold)
            s->n_dfault_zero++;
        else
            zero = 0;
    }
    s->zero_next = 0;
    /* After HD_EXCEEDED_* the amplifiers "toggle and then ramp" (OpenHaptics_ProgGuide.pdf, "Troubleshooting",
     * force kicking): the command ramps back linearly over force_error_ramp_ns instead of stepping to full
     * force, which could raise the same error again (a buzz) and latch after force_error_limit of them. */
    double gain = 1.0;
    if (!zero && s->ramp_since_ns >= 0) {
        gain = (double)(now - s->ramp_since_ns) / (double)s->force_error_ramp_ns;
        if (gain >= 1.0) {
            gain = 1.0;
            s->ramp_since_ns = -1;
        } else {
            s->n_ramp++;
        }
    }
    for (int j = 0; j < 3; j++)
        s->out[j] = zero ? 0.0 : gain * cmd[j];
    hd->set_doublev(s->cmd_enum, s->out);
    if (hd->scheduler_time_stamp) {
        double d = hd->scheduler_time_stamp();
        s->last_sched_ts = d;
        int64_t b = (int64_t)(d * 1e6);
        s->duty_hist[b < 0 ? 0 : b >= N_DUTY_BINS ? N_DUTY_BINS - 1 : b]++;
        if (d > s->duty_max_s)
            s->duty_max_s = d;
    }
    hd->end_frame(s->handle);

    for (int i = 0; i < 16; i++) {
        HDErrorInfo e = hd->get_error();
        if (e.errorCode == 0)
            break;
        on_error(s, e, now);
    }
    return HD_CALLBACK_CONTINUE;
}

/* ------------------------------------------------------------ the loop's side */
Servo *elsync_servo_create(void)
{
    Servo *s = calloc(1, sizeof(Servo));
    if (!s)
        return NULL;
    s->c_ns = -1;
    s->command_timeout_ns = 3000000;
    s->warm_clear_ns = 100000000;
    s->device_fault_hold_ns = 100000000;
    s->device_fault_clear_ns = 500000000;
    s->force_error_window_ns = 1000000000;
    s->force_error_limit = 10;
    s->force_error_ramp_ns = 50000000;
    s->ramp_since_ns = -1;
    s->in_scale_pos = 1e-3;
    s->read_gimbal = 1;
    return s;
}

void elsync_servo_destroy(Servo *s)
{
    free(s);
}

/* api: 8 function addresses in HdApi order (NULL allowed for the last three) */
int elsync_servo_configure(Servo *s, void **api, unsigned int handle, unsigned int cmd_enum, int read_gimbal,
                           double command_timeout_s, double warm_clear_s, double device_fault_hold_s,
                           double device_fault_clear_s, int force_error_limit, double force_error_window_s,
                           double force_error_ramp_s)
{
    if (!s || !api || !api[0] || !api[1] || !api[2] || !api[3] || !api[4])
        return 0;
    if (force_error_limit < 1 || force_error_limit > MAX_FORCE_ERRORS)
        return 0;
    if (!(force_error_ramp_s >= 0.0 && force_error_ramp_s <= 10.0))
        return 0;
    s->force_error_ramp_ns = (int64_t)(force_error_ramp_s * 1e9);
    memcpy(&s->api, api, sizeof(HdApi));
    s->handle = handle;
    s->cmd_enum = cmd_enum;
    s->read_gimbal = read_gimbal;
    s->command_timeout_ns = (int64_t)(command_timeout_s * 1e9);
    s->warm_clear_ns = (int64_t)(warm_clear_s * 1e9);
    s->device_fault_hold_ns = (int64_t)(device_fault_hold_s * 1e9);
    s->device_fault_clear_ns = (int64_t)(device_fault_clear_s * 1e9);
    s->force_error_limit = force_error_limit;
    s->force_error_window_ns = (int64_t)(force_error_window_s * 1e9);
    return 1;
}

typedef struct {
    uint64_t frame;
    int64_t t_ns;
    double sched_ts, q[3], gimbal[3], pos[3];
    uint32_t fault_code;
    int32_t fault_internal;
} Sample;

/* A consistent copy of the newest sample; 1, or 0 if none has been published yet. */
int elsync_servo_read(Servo *s, Sample *out)
{
    for (;;) {
        uint32_t a = __atomic_load_n(&s->seq, __ATOMIC_ACQUIRE);
        if (a & 1u)
            continue;
        out->frame = s->s_frame;
        out->t_ns = s->s_t_ns;
        out->sched_ts = s->s_sched_ts;
        memcpy(out->q, s->s_q, sizeof out->q);
        memcpy(out->gimbal, s->s_gimbal, sizeof out->gimbal);
        memcpy(out->pos, s->s_pos, sizeof out->pos);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        if (__atomic_load_n(&s->seq, __ATOMIC_RELAXED) == a)
            break;
    }
    out->fault_code = __atomic_load_n(&s->fault_code, __ATOMIC_ACQUIRE);
    out->fault_internal = s->fault_internal;
    return out->frame > 0;
}

/* the command block under its seqlock (the loop is its only writer) */
static void store_command(Servo *s, double c0, double c1, double c2, int64_t tick, int64_t c_ns)
{
    uint32_t a = s->cseq;
    __atomic_store_n(&s->cseq, a + 1, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    s->c_cmd[0] = c0;
    s->c_cmd[1] = c1;
    s->c_cmd[2] = c2;
    s->c_tick = tick;
    s->c_ns = c_ns;
    __atomic_store_n(&s->cseq, a + 2, __ATOMIC_RELEASE);
}

/* The loop's command (device units, already clamped), stamped now and with its tick. */
void elsync_servo_write(Servo *s, const double *cmd, int64_t tick)
{
    store_command(s, cmd[0], cmd[1], cmd[2], tick, mono_ns());
}

/* Forget the command: zero from the next frame, nothing counted as stale. */
void elsync_servo_clear(Servo *s)
{
    store_command(s, 0.0, 0.0, 0.0, s->c_tick, -1);
}

void elsync_servo_request_stop(Servo *s)
{
    __atomic_store_n(&s->stop_req, 1, __ATOMIC_RELEASE);
}

void elsync_servo_latch(Servo *s, unsigned int code)
{
    latch(s, code, 0, mono_ns());
}

/* Sleep (without the GIL: ctypes releases it) until a frame after `after_frame` is published, a fault
 * is latched, or `timeout_ns` passes.  Returns the newest frame count. */
uint64_t elsync_servo_wait(Servo *s, uint64_t after_frame, int64_t timeout_ns)
{
    int64_t deadline = mono_ns() + timeout_ns;
    __atomic_add_fetch(&s->waiters, 1, __ATOMIC_ACQ_REL);
    for (;;) {
        uint32_t w = __atomic_load_n(&s->frame32, __ATOMIC_ACQUIRE);
        uint64_t f = __atomic_load_n(&s->s_frame, __ATOMIC_ACQUIRE);
        if (f > after_frame || __atomic_load_n(&s->fault_code, __ATOMIC_ACQUIRE))
            break;   /* a new frame, or a fault (a non-finite reading publishes no sample) */
        int64_t left = deadline - mono_ns();
        if (left <= 0)
            break;
        struct timespec ts = {left / 1000000000LL, left % 1000000000LL};
        syscall(SYS_futex, &s->frame32, FUTEX_WAIT_PRIVATE, w, &ts, NULL, 0);
    }
    __atomic_sub_fetch(&s->waiters, 1, __ATOMIC_ACQ_REL);
    return __atomic_load_n(&s->s_frame, __ATOMIC_ACQUIRE);
}

/* Pop one event; 1 if there was one. */
int elsync_servo_pop_event(Servo *s, Event *out)
{
    uint32_t tail = s->ev_tail;
    if (tail == __atomic_load_n(&s->ev_head, __ATOMIC_ACQUIRE))
        return 0;
    *out = s->ev[tail % N_EVENTS];
    __atomic_store_n(&s->ev_tail, tail + 1, __ATOMIC_RELEASE);
    return 1;
}

/* Whether an event waits (the compiled loop asks every tick and hands the events to Python). */
int elsync_servo_events_pending(Servo *s)
{
    return s->ev_tail != __atomic_load_n(&s->ev_head, __ATOMIC_ACQUIRE);
}

/* An error the servo callback popped that an application-thread call caused; 1 if there was one. */
int elsync_servo_pop_app_error(Servo *s, HDErrorInfo *out)
{
    uint32_t tail = s->app_tail;
    if (tail == __atomic_load_n(&s->app_head, __ATOMIC_ACQUIRE))
        return 0;
    *out = s->app_err[tail % N_APP_ERRORS];
    __atomic_store_n(&s->app_tail, tail + 1, __ATOMIC_RELEASE);
    return 1;
}

/* A device-class error (warm motors, force, device fault, scheduler) the application thread popped: the
 * callback handles it at its next frame as if it had popped it.  0 if the hand-over ring is full. */
int elsync_servo_hand_error(Servo *s, unsigned int code, int internal)
{
    uint32_t head = s->hand_head;
    if (head - __atomic_load_n(&s->hand_tail, __ATOMIC_ACQUIRE) >= N_APP_ERRORS)
        return 0;
    HDErrorInfo e = {code, internal, s->handle};
    s->hand_err[head % N_APP_ERRORS] = e;
    __atomic_store_n(&s->hand_head, head + 1, __ATOMIC_RELEASE);
    return 1;
}

/* counters: frames, stale, warm, force-zero, device-fault-zero, fault-zero, events dropped, ramp frames,
 * application errors dropped */
void elsync_servo_counters(Servo *s, uint64_t *out9)
{
    uint64_t *out7 = out9;
    out7[0] = __atomic_load_n(&s->frames, __ATOMIC_RELAXED);
    out7[1] = __atomic_load_n(&s->n_stale, __ATOMIC_RELAXED);
    out7[2] = __atomic_load_n(&s->n_warm, __ATOMIC_RELAXED);
    out7[3] = __atomic_load_n(&s->n_force_zero, __ATOMIC_RELAXED);
    out7[4] = __atomic_load_n(&s->n_dfault_zero, __ATOMIC_RELAXED);
    out7[5] = __atomic_load_n(&s->n_fault_zero, __ATOMIC_RELAXED);
    out7[6] = __atomic_load_n(&s->n_events_dropped, __ATOMIC_RELAXED);
    out9[7] = __atomic_load_n(&s->n_ramp, __ATOMIC_RELAXED);
    out9[8] = __atomic_load_n(&s->n_app_dropped, __ATOMIC_RELAXED);
}

/* the frame-period histogram (bins of 10 us; copies min(max, N) bins), the longest period in *max_ns;
 * with reset != 0 it starts again */
int elsync_servo_periods(Servo *s, uint64_t *hist, int max, int64_t *max_ns, int reset)
{
    int n = max < N_PERIOD_BINS ? max : N_PERIOD_BINS;
    for (int i = 0; i < n; i++)
        hist[i] = s->period_hist[i];
    *max_ns = s->period_max_ns;
    if (reset) {
        memset(s->period_hist, 0, sizeof s->period_hist);
        s->period_max_ns = 0;
        memset(s->duty_hist, 0, sizeof s->duty_hist);
        s->duty_max_s = 0.0;
    }
    return n;
}

/* the duty histogram (1 us bins), its maximum in *max_s */
int elsync_servo_duty(Servo *s, uint64_t *hist, int max, double *max_s)
{
    int n = max < N_DUTY_BINS ? max : N_DUTY_BINS;
    for (int i = 0; i < n; i++)
        hist[i] = s->duty_hist[i];
    *max_s = s->duty_max_s;
    return n;
}

/* every HD code seen with its count; returns how many (at most max) */
int elsync_servo_codes(Servo *s, uint32_t *codes, uint64_t *counts, int max)
{
    int n = 0;
    for (int i = 0; i < N_CODES && n < max; i++) {
        uint32_t c = __atomic_load_n(&s->code_seen[i], __ATOMIC_ACQUIRE);
        if (!c)
            break;
        codes[n] = c;
        counts[n] = __atomic_load_n(&s->code_count[i], __ATOMIC_RELAXED);
        n++;
    }
    return n;
}

/* ------------------------------------------------ zero force from the first SIGINT / SIGTERM */
/* Python runs a signal's handler only between bytecodes of the main thread; a compiled loop can run ~100
 * ticks before it looks, writing fresh commands all the while.  This handler, installed in front of Python's
 * (and calling it), sets stop_req on every armed servo at once, so the next frame outputs zero whatever the
 * loop is doing. */
#define MAX_ARMED 4
static Servo *armed[MAX_ARMED];
static struct sigaction prev_action[2];
static const int armed_signals[2] = {SIGINT, SIGTERM};
static int handlers_installed;

static void on_stop_signal(int sig, siginfo_t *info, void *ctx)
{
    for (int i = 0; i < MAX_ARMED; i++) {
        Servo *s = __atomic_load_n(&armed[i], __ATOMIC_ACQUIRE);
        if (s)
            __atomic_store_n(&s->stop_req, 1, __ATOMIC_RELEASE);
    }
    const struct sigaction *p = &prev_action[sig == SIGTERM];
    if (p->sa_flags & SA_SIGINFO) {
        if (p->sa_sigaction)
            p->sa_sigaction(sig, info, ctx);
    } else if (p->sa_handler == SIG_DFL) {
        sigaction(sig, p, NULL);   /* the default action (terminate), once this handler returns */
        raise(sig);
    } else if (p->sa_handler != SIG_IGN) {
        p->sa_handler(sig);
    }
}

/* Arm `s`: SIGINT and SIGTERM set its stop request, then reach the handler installed before.  1 ok. */
int elsync_servo_arm_signals(Servo *s)
{
    int slot = -1;
    for (int i = 0; i < MAX_ARMED; i++) {
        Servo *a = __atomic_load_n(&armed[i], __ATOMIC_ACQUIRE);
        if (a == s)
            return 1;
        if (!a && slot < 0)
            slot = i;
    }
    if (slot < 0)
        return 0;
    if (!handlers_installed) {
        struct sigaction act;
        memset(&act, 0, sizeof act);
        act.sa_sigaction = on_stop_signal;
        act.sa_flags = SA_SIGINFO | SA_ONSTACK;
        sigemptyset(&act.sa_mask);
        for (int k = 0; k < 2; k++)
            if (sigaction(armed_signals[k], &act, &prev_action[k]) != 0)
                return 0;
        handlers_installed = 1;
    }
    __atomic_store_n(&armed[slot], s, __ATOMIC_RELEASE);
    return 1;
}

/* Disarm `s`; with none left armed, put back the handlers found at arming (unless someone replaced ours). */
void elsync_servo_disarm_signals(Servo *s)
{
    int left = 0;
    for (int i = 0; i < MAX_ARMED; i++) {
        if (__atomic_load_n(&armed[i], __ATOMIC_ACQUIRE) == s)
            __atomic_store_n(&armed[i], NULL, __ATOMIC_RELEASE);
        else if (__atomic_load_n(&armed[i], __ATOMIC_ACQUIRE))
            left = 1;
    }
    if (left || !handlers_installed)
        return;
    for (int k = 0; k < 2; k++) {
        struct sigaction cur;
        if (sigaction(armed_signals[k], NULL, &cur) == 0 && (cur.sa_flags & SA_SIGINFO) &&
            cur.sa_sigaction == on_stop_signal)
            sigaction(armed_signals[k], &prev_action[k], NULL);
    }
    handlers_installed = 0;
}

/* ------------------------------------------------ one-shot synchronous callbacks (start-up) */
typedef struct {
    HdApi api;
    HHD handle;
    HDenum style;           /* for hdUpdateCalibration */
    HDenum state;           /* hdCheckCalibration */
    uint32_t error_code;    /* first HD error seen, 0 = none */
} Calib;

static void first_error(const HdApi *hd, uint32_t *code)
{
    for (int i = 0; i < 16; i++) {
        HDErrorInfo e = hd->get_error();
        if (e.errorCode == 0)
            break;
        if (!*code)
            *code = e.errorCode;
    }
}

/* As the vendor's Calibration.c (danepowell/openhaptics usr/share/3DTouch/examples/HD/console/Calibration/
 * Calibration.c) does it, in separate synchronous callbacks, so no tick holds more than one frame
 * (OpenHaptics_Ref.pdf, hdBeginFrame: "Only one frame is allowed per device per scheduler tick"):
 * CalibrationStatusCallback reads the state inside one frame; UpdateCalibrationCallback, without a frame,
 * calls hdUpdateCalibration if the state is NEEDS_UPDATE; the application then reads the state again with
 * the first callback, in a later tick. */
unsigned int elsync_calibration_status_callback(void *data)
{
    Calib *c = (Calib *)data;
    const HdApi *hd = &c->api;
    hd->begin_frame(c->handle);
    c->state = hd->check_calibration();
    hd->end_frame(c->handle);
    first_error(hd, &c->error_code);
    return HD_CALLBACK_DONE;
}

unsigned int elsync_calibration_update_callback(void *data)
{
    Calib *c = (Calib *)data;
    const HdApi *hd = &c->api;
    c->state = hd->check_calibration();
    if (c->state == HD_CALIBRATION_NEEDS_UPDATE && hd->update_calibration)
        hd->update_calibration(c->style);
    first_error(hd, &c->error_code);
    return HD_CALLBACK_DONE;
}

/* the first sample, read synchronously before the servo callback is scheduled */
typedef struct {
    HdApi api;
    HHD handle;
    int read_gimbal;
    double q[3], gimbal[3], pos[3];
    uint32_t error_code, gimbal_error;
} First;

unsigned int elsync_first_sample_callback(void *data)
{
    First *f = (First *)data;
    const HdApi *hd = &f->api;
    hd->begin_frame(f->handle);
    hd->get_doublev(HD_CURRENT_JOINT_ANGLES, f->q);
    hd->get_doublev(HD_CURRENT_POSITION, f->pos);
    first_error(hd, &f->error_code);
    if (f->read_gimbal) {
        hd->get_doublev(HD_CURRENT_GIMBAL_ANGLES, f->gimbal);
        first_error(hd, &f->gimbal_error);   /* a device without gimbal angles: read none */
    }
    hd->end_frame(f->handle);
    first_error(hd, &f->error_code);
    return HD_CALLBACK_DONE;
}

int elsync_servo_sizes(int *out4)
{
    out4[0] = (int)sizeof(Sample);
    out4[1] = (int)sizeof(Event);
    out4[2] = (int)sizeof(Calib);
    out4[3] = (int)sizeof(First);
    return 4;
}
