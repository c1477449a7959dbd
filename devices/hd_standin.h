/*
 * hd_standin.h -- a stand-in for the OpenHaptics HD API (libHD.so).
 *
 * Exports the subset of the HD API that devices/touch.py uses, with the same
 * names, signatures and constant values as OpenHaptics (hdDefines.h 3.30,
 * hdScheduler.h), plus a few hdStandin* functions for tests (NOT part of the
 * HD API).  Inside is a simulated 3-joint Touch whose dynamics and
 * kinematics are the project's model elsync_rt/models/touch3.py (same
 * formulas, same defaults; positions in mm); see hd_standin.c.
 */
#ifndef HD_STANDIN_H
#define HD_STANDIN_H

#ifdef __cplusplus
extern "C" {
#endif

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDerror;
typedef unsigned int HDCallbackCode;
typedef unsigned long HDulong;
typedef unsigned long HDSchedulerHandle;
typedef unsigned short HDushort;
typedef unsigned char HDboolean;
typedef double HDdouble;
typedef const char *HDstring;

typedef struct {
    HDerror errorCode;
    int internalErrorCode;
    HHD hHD;
} HDErrorInfo;                                  /* 12 bytes, returned by value */

typedef HDCallbackCode (*HDSchedulerCallback)(void *pUserData);

#define HD_DEFAULT_DEVICE ((const char *)0)
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0u
#define HD_CALLBACK_CONTINUE 1u
#define HD_MIN_SCHEDULER_PRIORITY 0
#define HD_MAX_SCHEDULER_PRIORITY 65535
#define HD_DEFAULT_SCHEDULER_PRIORITY 32767

/* parameters */
#define HD_CURRENT_BUTTONS                0x2000
#define HD_CURRENT_POSITION               0x2050   /* mm   */
#define HD_CURRENT_VELOCITY               0x2051   /* mm/s */
#define HD_CURRENT_JOINT_ANGLES           0x2100   /* rad  */
#define HD_CURRENT_GIMBAL_ANGLES          0x2150   /* rad  */
#define HD_NOMINAL_MAX_FORCE              0x2603   /* N    */
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE   0x2604   /* N    */
#define HD_CURRENT_FORCE                  0x2700   /* N    */
#define HD_CURRENT_JOINT_TORQUE           0x2703   /* mN m */
/* capabilities */
#define HD_FORCE_OUTPUT                   0x4000
#define HD_MAX_FORCE_CLAMPING             0x4001
#define HD_FORCE_RAMPING                  0x4002
#define HD_SOFTWARE_FORCE_LIMIT           0x4003
#define HD_ONE_FRAME_LIMIT                0x4004

/* errors */
#define HD_SUCCESS                        0x0000
#define HD_INVALID_ENUM                   0x0100
#define HD_INVALID_VALUE                  0x0101
#define HD_INVALID_OPERATION              0x0102
#define HD_INVALID_INPUT_TYPE             0x0103
#define HD_BAD_HANDLE                     0x0104
#define HD_WARM_MOTORS                    0x0200
#define HD_EXCEEDED_MAX_FORCE             0x0201
#define HD_EXCEEDED_MAX_FORCE_IMPULSE     0x0202
#define HD_EXCEEDED_MAX_VELOCITY          0x0203
#define HD_FORCE_ERROR                    0x0204
#define HD_DEVICE_FAULT                   0x0300
#define HD_DEVICE_ALREADY_INITIATED       0x0301
#define HD_COMM_ERROR                     0x0302
#define HD_COMM_CONFIG_ERROR              0x0303
#define HD_TIMER_ERROR                    0x0304
#define HD_ILLEGAL_BEGIN                  0x0400
#define HD_ILLEGAL_END                    0x0401
#define HD_FRAME_ERROR                    0x0402
#define HD_INVALID_PRIORITY               0x0500
#define HD_SCHEDULER_FULL                 0x0501
#define HD_INVALID_LICENSE                0x0600

/* ---- HD API subset ---- */
HHD hdInitDevice(const char *name);
void hdDisableDevice(HHD hHD);
void hdMakeCurrentDevice(HHD hHD);
HHD hdGetCurrentDevice(void);
void hdBeginFrame(HHD hHD);
void hdEndFrame(HHD hHD);
HDErrorInfo hdGetError(void);
const char *hdGetErrorString(HDerror errorCode);
void hdEnable(HDenum cap);
void hdDisable(HDenum cap);
HDboolean hdIsEnabled(HDenum cap);
void hdGetDoublev(HDenum pname, HDdouble *params);
void hdSetDoublev(HDenum pname, const HDdouble *params);
void hdStartScheduler(void);
void hdStopScheduler(void);
void hdSetSchedulerRate(HDulong rate_hz);
void hdScheduleSynchronous(HDSchedulerCallback cb, void *data, HDushort priority);
HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort priority);
void hdUnschedule(HDSchedulerHandle handle);

/* ---- stand-in test controls (NOT part of the HD API) ---- */
/* Raise `code` after `after_ticks` scheduler ticks (<= 0: now).  Device-level
 * codes (HD_DEVICE_FAULT, HD_COMM_ERROR, HD_COMM_CONFIG_ERROR, HD_TIMER_ERROR)
 * latch: output forced to zero and the code raised again at every hdEndFrame
 * until hdDisableDevice; HD_COMM_ERROR / HD_COMM_CONFIG_ERROR also freeze the
 * reported state.  Force errors (0x200-0x204) zero the output once.
 * An injected error is pushed at the start of its tick, before the scheduled
 * callbacks run, so the application sees it on hdGetError after that tick's
 * hdEndFrame. */
void hdStandinInjectError(HDerror code, int after_ticks);
/* From `after_ticks` scheduler ticks on (<= 0: now), joint `joint` (1..3;
 * 0 = all three) reads `value`, which must be NaN or +-inf (else
 * HD_INVALID_VALUE and nothing changes): HD_CURRENT_JOINT_ANGLES, and through
 * them HD_CURRENT_POSITION / HD_CURRENT_VELOCITY, are non-finite; a broken
 * encoder: the plant itself (hdStandinGetJoints) is unaffected.  Latched
 * until the next hdInitDevice or hdStandinReset; no HD error is raised. */
void hdStandinInjectNonFinite(int joint, double value, int after_ticks);

/* Fault injection from the environment, so that a test can make a device in
 * another process (e.g. a live agent) fail mid-run without touching its code.
 *
 *   HD_STANDIN_INJECT="ITEM[,ITEM...]"       read at every hdInitDevice
 *   ITEM = WHAT@TICKS                         items separated by , ; or blanks
 *   WHAT = an HD error code: hex 0x0302, decimal 770, or its name
 *          HD_COMM_ERROR (the HD_ prefix and case optional)  -> as
 *          hdStandinInjectError(code, TICKS)
 *        | nan, inf, -inf, optionally with a joint 1..3 (nan2: the shoulder
 *          only)                                             -> as
 *          hdStandinInjectNonFinite(joint or 0, value, TICKS)
 *   TICKS = scheduler ticks counted from hdInitDevice (the scheduler ticks
 *          only once hdStartScheduler has run; 1 tick = 1 ms at 1 kHz);
 *          0 = at hdInitDevice (an error then makes the caller's start fail)
 *
 * e.g. HD_STANDIN_INJECT="0x0302@2000" (communication error 2 s into the
 * servo loop), "nan@2000", "HD_EXCEEDED_MAX_FORCE@1500", "inf3@500".  Only
 * codes named in this header are accepted.  A malformed value is refused
 * whole: hdInitDevice prints the reason on stderr, pushes HD_INVALID_VALUE
 * (internal -2) and returns HD_INVALID_HANDLE, so a typo never silently runs
 * a test without its fault.  At most 16 injections pending at once.
 *
 *   HD_STANDIN_REPORT=PATH                    read at every hdInitDevice
 *
 * makes hdDisableDevice write the session's report (hdStandinWriteReport)
 * to PATH (atomically: a temporary file renamed), i.e. what the stand-in
 * received from the application between hdInitDevice and hdDisableDevice. */

/* Parse `spec` as HD_STANDIN_INJECT and schedule it (all items or none).
 * Returns the number of items scheduled, or -1 (reason: hdStandinSpecError). */
int hdStandinInjectSpec(const char *spec);
const char *hdStandinSpecError(void);
/* Write the report of the current session (since hdInitDevice) to `path` as
 * one JSON object; returns 1, or 0 if the file could not be written.  The
 * "requested" command of a frame is what the application set in it with
 * hdSetDoublev (zero if nothing), before the stand-in zeroes it for a fault
 * or an exceeded force; frames are counted at their (outermost) hdEndFrame.
 *   ticks, frames                 scheduler ticks and frames of the session
 *   event_frame, event_tick       frames committed / tick when the first
 *                                 injection fired (-1, 0: none fired)
 *   events                        [{what, tick, frame}] every injection fired
 *                                 (what: "HD_COMM_ERROR", "nan", "inf2", ...)
 *   before, event, after          {frames, max_abs_torque_mNm,
 *                                 max_abs_force_N} of the requests in frames
 *                                 1..event_frame, in frame event_frame + 1
 *                                 (begun after the injection; an error is
 *                                 only seen by the application at its end),
 *                                 and in every later frame ("before" holds
 *                                 every frame when nothing fired)
 *   trailing_zero_frames          frames at the end that requested exactly 0
 *   nonfinite_rejected            hdSetDoublev calls refused as non-finite
 *   last_requested_torque_mNm / _force_N, last_committed_torque_mNm /
 *   _force_N                      the last frame's request, and what it
 *                                 committed to the motors
 *   held_motor_torque_Nm          the motor torque computed at the last commit
 *   force_output_enabled, nonfinite_reading, fault (name or null)  now */
int hdStandinWriteReport(const char *path);
/* Place the device: joint angles (rad), velocity set to zero.  The held motor
 * torque keeps its value until the next hdEndFrame recomputes it here. */
void hdStandinSetJoints(const double *q3);
void hdStandinGetJoints(double *q3);
/* Total joint torque the simulated motors apply now (N m): tau = J(q)^T F +
 * tau_joint computed at the last hdEndFrame at that moment's joint angles and
 * held until the next; zero when output is off or faulted. */
void hdStandinGetOutput(double *tau3_Nm);
/* Atomically: the joint angles (rad) the held motor torque was computed at
 * (those of the last commit) and that torque (N m, as hdStandinGetOutput).
 * Either pointer may be NULL. */
void hdStandinGetOutputState(double *q3, double *tau3_Nm);
/* Command committed by the last hdEndFrame (what the motors were last told,
 * zeroed by faults; kept after hdDisableDevice).  Returns the number of
 * frames committed since the library was loaded. */
unsigned long long hdStandinGetLastFrame(double *force3_N, double *torque3_mNm);
/* hdInitDevice(name) fails with `code` (and HD_INVALID_HANDLE) for this name.
 * Default: "Bad Device", HD_DEVICE_FAULT. */
void hdStandinSetBadName(const char *name, HDerror code);
/* The plant: touch3's parameters th = (a1 a2 a3 a4 g1 g2 fd1 fd2 fd3)
 * (kg m^2 x4, N m x2, N m s x3) and geometry geo = (l1 l2 y0 z0) (m); NULL
 * keeps the current one.  Defaults: touch3.DEFAULT_PARAMS and
 * touch3.DEFAULT_GEOMETRY.  Returns 1, or 0 (nothing changed) unless all
 * finite, M positive definite (a1, a2, a4 > 0, a3^2 < 4 a2 a4), fd >= 0 and
 * l1, l2 > 0. */
int hdStandinSetModel(const double *th9, const double *geo4);
void hdStandinGetModel(double *th9, double *geo4);
/* Shorthand: viscous friction fd1..fd3 (N m s/rad; NULL or negative entries
 * keep it) and the gravity amplitudes on joints 2 and 3 (touch3's g1, g2, N m):
 * G = (0, g2 cos q2, g3 sin q3).  inertia3 must be NULL (the inertia is
 * touch3's M(q); use hdStandinSetModel): non-NULL, or non-finite g2/g3,
 * raises HD_INVALID_VALUE and changes nothing. */
void hdStandinSetParams(const double *inertia3, const double *damping3, double g2, double g3);
/* Integrate the plant by dt_s seconds (RK4, substeps <= 1 ms, motor torque
 * held), as the scheduler does every tick, for deterministic tests.  Only
 * while the scheduler is stopped and for 0 < dt_s <= 10; returns 1, else 0. */
int hdStandinAdvance(double dt_s);
void hdStandinSetMaxForce(double nominal_N, double continuous_N);
unsigned long long hdStandinTicks(void);
int hdStandinSchedulerRunning(void);
int hdStandinIsInitialized(void);
/* Back to defaults (model, bad name, pose); drops pending injections, an
 * active non-finite reading, the session report and the error stack.  Only
 * when the device is not initialized (else no-op, 0). */
int hdStandinReset(void);

#ifdef __cplusplus
}
#endif
#endif /* HD_STANDIN_H */
