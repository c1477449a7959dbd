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
typedef float HDfloat;
typedef int HDint;
typedef const char *HDstring;
typedef unsigned int HDWaitCode;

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

/* parameters (hdDefines.h; units and allowed types from OpenHaptics_Ref.pdf, Appendix A) */
#define HD_CURRENT_BUTTONS                0x2000   /* HDint bitmask */
#define HD_CURRENT_INKWELL_SWITCH         0x2002   /* HDboolean (hdGetIntegerv also accepted) */
#define HD_CURRENT_POSITION               0x2050   /* mm   */
#define HD_CURRENT_VELOCITY               0x2051   /* mm/s */
#define HD_CURRENT_JOINT_ANGLES           0x2100   /* rad  */
#define HD_CURRENT_GIMBAL_ANGLES          0x2150   /* rad  */
#define HD_VERSION                        0x2500   /* HDstring */
#define HD_DEVICE_MODEL_TYPE              0x2501   /* HDstring */
#define HD_DEVICE_DRIVER_VERSION          0x2502   /* HDstring */
#define HD_DEVICE_VENDOR                  0x2503   /* HDstring */
#define HD_DEVICE_SERIAL_NUMBER           0x2504   /* HDstring */
#define HD_INPUT_DOF                      0x2553   /* HDint */
#define HD_OUTPUT_DOF                     0x2554   /* HDint */
#define HD_CALIBRATION_STYLE              0x2555   /* HDint bitmask of HD_CALIBRATION_* styles */
#define HD_UPDATE_RATE                    0x2600   /* Hz, HDint or HDdouble */
#define HD_INSTANTANEOUS_UPDATE_RATE      0x2601   /* Hz, HDint or HDdouble */
#define HD_NOMINAL_MAX_FORCE              0x2603   /* N    */
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE   0x2604   /* N    */
#define HD_MOTOR_TEMPERATURE              0x2605   /* 3 x HDdouble, 0 (room) .. 1 (overheat) */
#define HD_SOFTWARE_VELOCITY_LIMIT        0x2606   /* mm/s; also a capability */
#define HD_SOFTWARE_FORCE_IMPULSE_LIMIT   0x2607   /* N/ms; also a capability */
#define HD_CURRENT_FORCE                  0x2700   /* N    */
#define HD_CURRENT_JOINT_TORQUE           0x2703   /* mN m */
/* capabilities */
#define HD_FORCE_OUTPUT                   0x4000
#define HD_MAX_FORCE_CLAMPING             0x4001
#define HD_FORCE_RAMPING                  0x4002
#define HD_SOFTWARE_FORCE_LIMIT           0x4003
#define HD_ONE_FRAME_LIMIT                0x4004
/* HD_SOFTWARE_VELOCITY_LIMIT and HD_SOFTWARE_FORCE_IMPULSE_LIMIT are capabilities too (Ref Table A-10) */

/* calibration return values and styles (hdDefines.h) */
#define HD_CALIBRATION_OK                 0x5000
#define HD_CALIBRATION_NEEDS_UPDATE       0x5001
#define HD_CALIBRATION_NEEDS_MANUAL_INPUT 0x5002
#define HD_CALIBRATION_ENCODER_RESET      (1 << 0)
#define HD_CALIBRATION_AUTO               (1 << 1)
#define HD_CALIBRATION_INKWELL            (1 << 2)

/* hdWaitForCompletion codes (hdScheduler.h) */
#define HD_WAIT_CHECK_STATUS              0
#define HD_WAIT_INFINITE                  1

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
void hdGetFloatv(HDenum pname, HDfloat *params);
void hdGetIntegerv(HDenum pname, HDint *params);
void hdGetBooleanv(HDenum pname, HDboolean *params);
HDstring hdGetString(HDenum pname);
void hdSetDoublev(HDenum pname, const HDdouble *params);
HDenum hdCheckCalibration(void);
void hdUpdateCalibration(HDenum style);
void hdStartScheduler(void);
void hdStopScheduler(void);
void hdSetSchedulerRate(HDulong rate_hz);
void hdScheduleSynchronous(HDSchedulerCallback cb, void *data, HDushort priority);
HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort priority);
void hdUnschedule(HDSchedulerHandle handle);
HDboolean hdWaitForCompletion(HDSchedulerHandle handle, HDWaitCode param);
HDdouble hdGetSchedulerTimeStamp(void);

/* ---- What the added HD calls model (sources: the OpenHaptics 3.x headers, examples and
 * manuals in github.com/danepowell/openhaptics, below "OH:"; details in hd_standin.c) ----
 *
 * hdGetIntegerv    HD_CURRENT_BUTTONS (0: the stand-in has no buttons), HD_CURRENT_INKWELL_SWITCH,
 *                  HD_CALIBRATION_STYLE (= HD_CALIBRATION_INKWELL), HD_INPUT_DOF (6),
 *                  HD_OUTPUT_DOF (3), HD_UPDATE_RATE, HD_INSTANTANEOUS_UPDATE_RATE (Hz, rounded).
 *                  A parameter hdGetDoublev knows but that is not integer: HD_INVALID_INPUT_TYPE;
 *                  an unknown one: HD_INVALID_ENUM (OH: usr/share/3DTouch/doc/OpenHaptics_Ref.pdf,
 *                  hdGet errors and Table A-1..A-6).
 * hdGetBooleanv    HD_CURRENT_INKWELL_SWITCH (its documented type, OH Ref Table A-1).
 * hdGetDoublev     also HD_MOTOR_TEMPERATURE (3 values, 0..1), HD_SOFTWARE_VELOCITY_LIMIT (mm/s),
 *                  HD_SOFTWARE_FORCE_IMPULSE_LIMIT (N/ms), HD_UPDATE_RATE (measured average, Hz),
 *                  HD_INSTANTANEOUS_UPDATE_RATE (1/T of the last tick, Hz: the vendor's
 *                  ServoLoopRate example reads it with hdGetDoublev), HD_CURRENT_GIMBAL_ANGLES
 *                  (rad, settable with hdStandinSetGimbal; default 0).
 * hdSetDoublev     HD_CURRENT_FORCE / HD_CURRENT_JOINT_TORQUE only inside a frame (else
 *                  HD_FRAME_ERROR); a frame that sets the joint torque sends no force (it
 *                  "will override the HD_CURRENT_FORCE value", OH ProgGuide "Force/Torque
 *                  Control").  Also HD_SOFTWARE_VELOCITY_LIMIT / HD_SOFTWARE_FORCE_IMPULSE_LIMIT
 *                  (in or out of a frame; finite and > 0, else HD_INVALID_VALUE).  Reset to the
 *                  defaults (1200 mm/s, 4 N/ms: assumptions) at every hdInitDevice.
 * hdBeginFrame     one outermost frame per device per scheduler tick while the scheduler runs
 *                  (else HD_ILLEGAL_BEGIN, no frame opened); nesting allowed;
 *                  hdDisable(HD_ONE_FRAME_LIMIT) lifts it (OH Ref hdBeginFrame).
 * hdStartScheduler a second call while it runs: HD_INVALID_OPERATION (an assumption).
 * hdGetFloatv      the parameters of hdGetDoublev, as floats.
 * The rules, their sources, and the table of assumptions: the header comment of hd_standin.c
 * ("Frames and threads", "ASSUMPTIONS") and docs/standin.md.
 * hdEnable/hdDisable/hdIsEnabled  also HD_SOFTWARE_VELOCITY_LIMIT and
 *                  HD_SOFTWARE_FORCE_IMPULSE_LIMIT: the checks (on after hdInitDevice).
 * hdGetString      HD_DEVICE_MODEL_TYPE "Touch" (the string CHAI3D's chai3d/chai3d
 *                  src/devices/CPhantomDevices.cpp matches for the Touch), HD_DEVICE_SERIAL_NUMBER
 *                  "STANDIN-00000000" (not a real serial), HD_DEVICE_VENDOR, HD_VERSION ("3.00.66",
 *                  the HD_VERSION_* numbers of OH hdDefines.h), HD_DEVICE_DRIVER_VERSION.  Other
 *                  enums: HD_INVALID_ENUM and "".  Static strings; never NULL.
 * hdCheckCalibration / hdUpdateCalibration   see "Calibration" in hd_standin.c: the Touch supports
 *                  HD_CALIBRATION_INKWELL only; NEEDS_MANUAL_INPUT -> (stylus in the inkwell while
 *                  the scheduler runs) -> NEEDS_UPDATE -> hdUpdateCalibration(INKWELL) -> OK.  An
 *                  unsupported style raises HD_DEVICE_FAULT (internal -(int)style, not latched),
 *                  "if the calibration type could not be performed on the device" (OH Ref 2-3).
 *                  While not OK, joint angles read HD_STANDIN_CAL_OFFSET_RAD off.
 * hdWaitForCompletion  HD_WAIT_CHECK_STATUS: 1 while the operation is scheduled (active, not done);
 *                  HD_WAIT_INFINITE: blocks until it is not, then 1; 0 (no wait) if called from
 *                  the scheduler thread or while the scheduler is stopped with it still active.
 *                  Another param: HD_INVALID_VALUE, 0 (OH hdScheduler.h, Ref 3-7).
 * hdGetSchedulerTimeStamp  seconds since the start of the current scheduler tick (of the current
 *                  outermost frame while the scheduler is stopped; 0 before either).
 * Force / velocity checks, the servo watchdog and the motor temperature model act at the
 * outermost hdEndFrame and in the scheduler; see "How the real device behaves" in hd_standin.c. */

/* Joint-angle error of an uncalibrated device (rad, added to HD_CURRENT_JOINT_ANGLES while
 * hdCheckCalibration() != HD_CALIBRATION_OK).  An assumption: no public figure exists; the
 * vendor only says an uncalibrated device "may believe the device position is in the corner of
 * the workspace" (OH Ref ch. 2). */
#define HD_STANDIN_CAL_OFFSET_RAD {0.15, -0.12, 0.10}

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
 *                                 (what: "HD_COMM_ERROR", "nan", "inf2", ...), and
 *                                 the device's own events: "watchdog" (a trip) and
 *                                 "HD_WARM_MOTORS" (motors became warm); at most 16.
 *                                 Only injections set event_frame / event_tick.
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
 *   watchdog_trips, watchdog_budget_s, watchdog_recover_s, watchdog_tripped
 *   warm_episodes, warm_frames     times the motors became warm; frames that raised
 *                                 HD_WARM_MOTORS
 *   impulse_errors, velocity_errors  frames zeroed for HD_EXCEEDED_MAX_FORCE_IMPULSE /
 *                                 HD_EXCEEDED_MAX_VELOCITY
 *   motor_temperature [3], calibration ("ok", "needs_update", "needs_manual_input"),
 *   rate_jitter_hz ([min, max] or null)
 *   app_thread_queries, first_app_thread_query   state queries from a thread other than the
 *                                 scheduler's while it ran (hdStandinAppThreadQueries), and the
 *                                 first one's parameter ("0x2050") or null
 *   trace_rows, trace_dropped
 *   force_output_enabled, nonfinite_reading, fault (name or null)  now
 *
 * HD_STANDIN_TRACE=PATH (read at every hdInitDevice, which then allocates room for 20 minutes
 * of frames at 1 kHz, 1.2e6 rows; later frames are counted as dropped) makes hdDisableDevice
 * write every committed (outermost hdEndFrame) frame of the session to PATH as CSV, atomically
 * (temporary file renamed), with the header
 *   t_s,frame,req_tau1_mNm,req_tau2_mNm,req_tau3_mNm,req_f1_N,req_f2_N,req_f3_N,
 *   applied_tau1_Nm,applied_tau2_Nm,applied_tau3_Nm
 * t_s: CLOCK_MONOTONIC seconds of the commit; frame: 1-based frame number of the session;
 * req_*: what the application set in that frame (0 if nothing), before any zeroing; applied_*:
 * the motor torque the device outputs after that commit, after the stand-in's own zeroing
 * (latched fault, force errors, watchdog, warm motors, force output disabled). */
int hdStandinWriteReport(const char *path);
/* Place the device: joint angles (rad), velocity set to zero.  The held motor
 * torque keeps its value until the next hdEndFrame recomputes it here. */
void hdStandinSetJoints(const double *q3);
void hdStandinGetJoints(double *q3);
/* Total joint torque the simulated motors apply now (N m): tau = J(q)^T F +
 * tau_joint (F = 0 in a frame that set the joint torque) computed at the last hdEndFrame at that moment's joint angles (as
 * the device believes them: with the calibration error while uncalibrated) and
 * held until the next; zero when output is off or faulted, while the motors are
 * warm, and while the servo watchdog has cut them (also when the gap since the
 * last device update already exceeds the budget but the blocked scheduler has
 * not noticed yet). */
void hdStandinGetOutput(double *tau3_Nm);
/* Atomically: the joint angles (rad) the held motor torque was computed at
 * (those the device believed at the last commit: the plant's, plus the
 * calibration error while uncalibrated) and that torque (N m, as
 * hdStandinGetOutput).  Either pointer may be NULL. */
void hdStandinGetOutputState(double *q3, double *tau3_Nm);
/* Command committed by the last hdEndFrame (what the motors were last told,
 * the force zero when the frame's joint torque overrode it,
 * zeroed by faults and by force errors -- exceeded force, impulse or velocity;
 * kept after hdDisableDevice).  Warm motors and the watchdog do not change it:
 * they cut the output (hdStandinGetOutput) instead.  Returns the number of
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
/* The SCHED_FIFO priority the scheduler (servo) thread got (0: normal priority).  The real HDAPI
 * runs "a high frequency, high priority thread" (OpenHaptics_ProgGuide, The Scheduler); the
 * stand-in asks for SCHED_FIFO at $HD_STANDIN_SCHED_PRIORITY (default 80; 0 = do not ask) when
 * hdStartScheduler starts it, and runs at normal priority where the OS refuses. */
int hdStandinSchedulerPriority(void);
int hdStandinIsInitialized(void);
/* State queries (hdGetDoublev, hdGetFloatv, hdGetIntegerv, hdGetBooleanv, hdGetString,
 * hdCheckCalibration) made from a thread other than the scheduler thread while the scheduler
 * runs, which the vendor documents as unsafe ("These calls can be made safely in the
 * application, but only when the scheduler is not running", OpenHaptics_ProgGuide.pdf, "Haptic
 * Device Operations").  Counted, never an HD error.  Reset by hdInitDevice and hdStandinReset;
 * also in the HD_STANDIN_REPORT JSON ("app_thread_queries", "first_app_thread_query").
 * hdStandinFirstAppThreadQuery: the parameter of the first one (HD_STANDIN_QUERY_CHECK_CALIBRATION
 * for hdCheckCalibration), 0 if none. */
#define HD_STANDIN_QUERY_CHECK_CALIBRATION 0x10000u
unsigned long long hdStandinAppThreadQueries(void);
unsigned int hdStandinFirstAppThreadQuery(void);
/* ---- stand-in controls for the modelled device behaviours (NOT part of the HD API) ----
 * Environment variables (all read at every hdInitDevice; a malformed value makes hdInitDevice
 * print the reason on stderr, push HD_INVALID_VALUE (internal -2) and return HD_INVALID_HANDLE,
 * as for HD_STANDIN_INJECT; unset or empty: the current setting is kept):
 *   HD_STANDIN_WATCHDOG="BUDGET_MS,RECOVER_MS" or "off"   -> hdStandinSetWatchdog
 *   HD_STANDIN_CALIBRATION=ok|needs_update|needs_manual_input  -> hdStandinSetCalibration
 *   HD_STANDIN_THERMAL="T_PEAK_S,TAU_COOL_S[,CLEAR]"      -> hdStandinSetThermal
 *   HD_STANDIN_RATE="MIN_HZ-MAX_HZ[:SEED]" or "off"        -> hdStandinSetRateJitter
 *   HD_STANDIN_TRACE=PATH         per-frame CSV of the session, written by hdDisableDevice
 *   HD_STANDIN_INIT_ERROR="CODE[:INTERNAL]"  hdInitDevice fails: pushes (CODE, INTERNAL, or -1
 *                                 if omitted) and returns HD_INVALID_HANDLE.  CODE as in
 *                                 HD_STANDIN_INJECT: hex 0x0302, decimal, or a name
 *                                 (HD_COMM_ERROR, COMM_ERROR); INTERNAL a decimal int. */

/* Servo watchdog (hardware "needs frequent updates to stay alive", OH ErrorHandling.c).  While
 * the device is initialized, HD_FORCE_OUTPUT is enabled and the scheduler runs, the device must
 * be updated at least every budget_s seconds; an update is an outermost hdEndFrame or the end of
 * a scheduler tick.  A longer gap (measured at each tick start, tick end and commit, and by
 * hdStandinGetOutput) trips it: motors output zero, HD_DEVICE_FAULT (internal
 * HD_STANDIN_WATCHDOG_INTERNAL) is pushed once per trip, not latched; output comes back after
 * recover_s seconds of regular updates.  Defaults 0.010 s and 0.100 s (assumptions: no public
 * figure).  budget_s == 0 disables it.  Returns 1, or 0 (nothing changed) unless
 * 0 <= budget_s <= 10 and 0 <= recover_s <= 60 (finite).  Trips count per session
 * (report "watchdog_trips", event "watchdog"). */
#define HD_STANDIN_WATCHDOG_INTERNAL (-3001)
int hdStandinSetWatchdog(double budget_s, double recover_s);
void hdStandinGetWatchdog(double *budget_s, double *recover_s);
/* Trips this session and whether the watchdog holds the motors off now (either pointer NULL). */
void hdStandinGetWatchdogState(unsigned long long *trips, int *tripped);

/* Calibration state now (HD_CALIBRATION_OK / _NEEDS_UPDATE / _NEEDS_MANUAL_INPUT; else 0 and
 * nothing changes).  It persists across sessions ("This calibration persists from session to
 * session", OH ProgGuide 5-9); default OK; hdStandinReset -> OK. */
int hdStandinSetCalibration(HDenum state);
/* The stylus is in the inkwell (1) or not (0): HD_CURRENT_INKWELL_SWITCH.  While it is and the
 * calibration needs manual input, the next scheduler tick finds calibration data:
 * NEEDS_MANUAL_INPUT -> NEEDS_UPDATE.  The stand-in does not move the arm to the inkwell pose. */
void hdStandinSetInkwell(int in_inkwell);
/* The three values of HD_STANDIN_CAL_OFFSET_RAD (rad). */
void hdStandinGetCalibrationOffset(double *off3);
/* HD_CURRENT_GIMBAL_ANGLES (rad); NULL -> 0.  Persists; hdStandinReset -> 0. */
void hdStandinSetGimbal(const double *angles3);
/* Joint velocities of the plant (rad/s), e.g. to test the velocity limit; positions unchanged. */
void hdStandinSetJointVelocity(const double *qd3);

/* Motor temperature model (normalized: 0 room, 1 overheat, OH PreventWarmMotors.c).  Per motor j,
 * with r = |applied motor torque_j| / (HD_NOMINAL_MAX_CONTINUOUS_FORCE * 0.135 m):
 *   dT/dt = max(r^2 - 1, 0) / (((peak/cont)^2 - 1) * t_peak_s) - T / tau_cool_s
 * (I^2 heating only above the continuous rating; t_peak_s = time to overheat from room
 * temperature at the peak force HD_NOMINAL_MAX_FORCE if there were no cooling).  At T >= 1 the
 * device is warm: motors output zero and every outermost hdEndFrame raises HD_WARM_MOTORS, until
 * every T < clear.  Defaults t_peak_s = 20, tau_cool_s = 60, clear = 0.5 (assumptions).
 * Returns 1, or 0 (nothing changed) unless t_peak_s > 0, tau_cool_s > 0, 0 < clear < 1.
 * Temperatures persist across sessions; they change only while the plant is integrated
 * (scheduler ticks, hdStandinAdvance). */
int hdStandinSetThermal(double t_peak_s, double tau_cool_s, double clear);
/* Set the temperatures (3 values >= 0; e.g. to start warm), re-evaluating the warm state. */
void hdStandinSetMotorTemperature(const double *temp3);

/* Servo rate jitter (the real rate varies: "hdrate varies with time 700-900",
 * github.com/Carrot404/Touch_ROS_Drivers_Applications touch_driver/src/touch_driver/
 * GeomagicProxy.cpp).  Each scheduler tick's period is drawn uniformly in [1/max_hz, 1/min_hz]
 * (xorshift64* seeded with seed; 0 -> a fixed default seed), instead of 1/hdSetSchedulerRate.
 * (0, 0, any) turns it off (default).  Returns 1, or 0 (nothing changed) unless
 * 1 <= min_hz <= max_hz <= 10000, or both 0.  Takes effect at the next tick. */
int hdStandinSetRateJitter(double min_hz, double max_hz, unsigned long long seed);

/* Back to defaults (model, bad name, pose, and every control above: watchdog, calibration,
 * inkwell, gimbal, temperatures and thermal constants, rate jitter, trace buffer); drops pending
 * injections, an active non-finite reading, the session report and the error stack.  Only
 * when the device is not initialized (else no-op, 0). */
int hdStandinReset(void);

#ifdef __cplusplus
}
#endif
#endif /* HD_STANDIN_H */
