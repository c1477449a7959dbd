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
 *   is only legal inside a frame (else HD_FRAME_ERROR); hdEndFrame
 *   (outermost) commits the command to the motors.  A frame that sets
 *   nothing commits zero.  Joint torque overrides force: a frame that set
 *   HD_CURRENT_JOINT_TORQUE sends no Cartesian force.  At the commit the
 *   motor torque tau = J(q)^T F + tau_joint (F = 0 when overridden) is
 *   computed at the joint angles of that moment (those the frame read) and
 *   held until the next commit (zero-order hold, as the project's simulator
 *   holds tau over a tick).  One outermost frame per device per scheduler
 *   tick (HD_ILLEGAL_BEGIN).  See "Frames and threads" below.
 *   The motors output only if hdEnable(HD_FORCE_OUTPUT) was called (off
 *   after hdInitDevice).
 * - Force limit: at commit, |F| > HD_NOMINAL_MAX_FORCE, or any
 *   |tau_joint| > HD_NOMINAL_MAX_FORCE * TORQUE_ARM (0.135 m, fixed, whatever
 *   the geometry; an ASSUMPTION), raises
 *   HD_EXCEEDED_MAX_FORCE and that frame outputs zero (relative tolerance
 *   1e-6; the zero frame is an ASSUMPTION, see the table below).  Then, in
 *   this order, the force-impulse and the velocity limits
 *   (HD_EXCEEDED_MAX_FORCE_IMPULSE / _VELOCITY, that frame outputs zero; one
 *   error per frame), and HD_WARM_MOTORS every frame while the motors are
 *   warm; see "Device safety" below.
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
 *   shoulder 0..1.75, elbow q3 - q2 in -0.81..1.25 rad (touch3.JOINT_RANGES on
 *   touch3.limit_coords: the elbow's range is on its angle relative to link 1).
 *   Integration: classical RK4, substeps <= 1 ms, motor torque held, at most
 *   100 ms of real time per tick (hdStandinAdvance steps it by hand).
 *
 * Forward kinematics (touch3.fk; OpenHaptics' absolute elbow angle), in the
 * OpenHaptics device frame (x right, y up, z toward the user), metres:
 *   rho = l1 cos q2 + l2 sin q3,  h = l1 sin q2 - l2 cos q3,
 *   x = -sin q1 rho,  y = y0 + h,  z = z0 + cos q1 rho,
 *   geo = (l1, l2, y0, z0) = touch3.DEFAULT_GEOMETRY = (0.135, 0.135, 0, -0.14)
 * ((0, y0, z0) is the shoulder; fk = 0 at touch3.CENTER_POSTURE), and J = df/dq =
 * touch3.jacobian.  The axes are OpenHaptics_Ref table A-1's ("Right is +x, up is +y,
 * toward user is +z"), the joint signs its "Turet Left +, Thigh Up +, Shin Up +"; the chain
 * matches Carrot404/Touch_ROS_Drivers_Applications touch_description/urdf/touch.urdf (see
 * elsync_rt/models/touch3.py).  HD_CURRENT_POSITION reports 1000 * (x, y, z) mm,
 * HD_CURRENT_VELOCITY 1000 * J qd mm/s.
 *
 * How the real device behaves, and where each behaviour comes from
 * ------------------------------------------------------------------
 * "OH:" = the OpenHaptics 3.x SDK files in the public repository
 * github.com/danepowell/openhaptics (headers usr/include/HD/, examples
 * usr/share/3DTouch/examples/HD/console/, manuals usr/share/3DTouch/doc/
 * OpenHaptics_Ref.pdf and OpenHaptics_ProgGuide.pdf).  Every figure that
 * no public source gives is marked ASSUMPTION and listed in the table at the
 * end of this comment (also docs/standin.md).
 *
 * Frames and threads (the rules the vendor's library enforces).
 *   1. One frame per device per scheduler tick.  OpenHaptics_Ref.pdf,
 *   hdBeginFrame: "Only one frame is allowed per device per scheduler tick
 *   unless HD_ONE_FRAME_LIMIT is disabled. However, frames for the same device
 *   can be nested within a scheduler tick."  Errors: "HD_ILLEGAL_BEGIN if a
 *   frame was already completed for the current device within the current
 *   scheduler tick."  OpenHaptics_ProgGuide.pdf, "Frames" (troubleshooting):
 *   frame errors include "Having more than one frame for a particular device
 *   within a single scheduler tick, if HD_ONE_FRAME_LIMIT is enabled"; its
 *   example schedules a begin at HD_MAX_SCHEDULER_PRIORITY and an end at
 *   HD_MIN_SCHEDULER_PRIORITY, so other callbacks' frames nest inside.  (The
 *   Ref's Table A-15 also says HD_ILLEGAL_BEGIN is for a begin "when already in
 *   that device's frame"; that contradicts the nesting the hdBeginFrame page
 *   and the ProgGuide example allow, so nesting is allowed here.)  Model: an
 *   outermost hdBeginFrame while the scheduler runs, in a tick in which an
 *   outermost frame of the device was already completed (hdEndFrame), raises
 *   HD_ILLEGAL_BEGIN -- whichever thread calls it (the tick is the scheduler's
 *   tick under way: the limit is per device, not per thread).  The rejected
 *   begin does nothing (no snapshot, no frame opened): sets before the
 *   matching end are HD_FRAME_ERROR and the end is HD_ILLEGAL_END ("hdEndFrame()
 *   for a device was called without a matching hdBeginFrame()", Table A-15).
 *   While the scheduler is stopped there is no scheduler tick, so frames the
 *   application makes then (allowed: "These calls can be made safely in the
 *   application, but only when the scheduler is not running", ProgGuide
 *   "Haptic Device Operations") are not limited.  hdDisable(HD_ONE_FRAME_LIMIT)
 *   (0x4004, OH hdDefines.h; on after hdInitDevice: "Most are turned on by
 *   default", Ref hdEnable) lifts the limit.
 *   2. Setting force outputs outside a frame: HD_FRAME_ERROR, "A function that
 *   is restricted to being called within a frame was called outside of one"
 *   (Ref Table A-15); ProgGuide "Haptic Frames": "Setting state outside a frame
 *   typically results in an error"; "Frames": "Setting state for a device,
 *   outside a frame for that device".  Restricted: HD_CURRENT_FORCE and
 *   HD_CURRENT_JOINT_TORQUE.  The software limits (HD_SOFTWARE_VELOCITY_LIMIT,
 *   HD_SOFTWARE_FORCE_IMPULSE_LIMIT) stay settable anywhere (the manuals say
 *   "typically"; a reading, in the table).  Getting state outside a frame is
 *   legal: it "typically returns the state from the last frame" (ProgGuide
 *   "Haptic Frames").  hdCheckCalibration / hdUpdateCalibration are not
 *   restricted: OH Calibration/Calibration.c calls them outside a frame
 *   (UpdateCalibrationCallback).
 *   3. Joint torque overrides force.  ProgGuide "Force/Torque Control"
 *   (Caution): "setting the value of HD_CURRENT_JOINT_TORQUE will override the
 *   HD_CURRENT_FORCE value, although setting HD_CURRENT_GIMBAL_TORQUE will not
 *   affect the value of HD_CURRENT_FORCE."  No order is given, so a frame that
 *   set the joint torque (any value, before or after the force) commits the
 *   joint torque alone; the force is neither output nor checked.
 *   4. One error stack.  ProgGuide "Error Handling" (troubleshooting): "There
 *   is only one error stack, so errors that occur in the scheduler thread will
 *   appear when queried by the application."  One process-wide stack here.
 *   5. One scheduler.  Ref hdStartScheduler: "There is only one scheduler, so
 *   it needs to be started once, no matter how many devices one is using."  A
 *   second hdStartScheduler while it runs raises HD_INVALID_OPERATION (no code
 *   is documented: an ASSUMPTION) and leaves it running.  hdInitDevice of an
 *   open device: "HD_DEVICE_ALREADY_INITIATED if the device was already
 *   initiated" (Ref hdInitDevice).
 *   6. State queries from the application while the scheduler runs.
 *   ProgGuide "Haptic Device Operations": "Directly making calls to getting
 *   state, starting and ending frames, enabling and disabling capabilities,
 *   etc. within the application is not thread safe and will typically result
 *   in an error. These calls can be made safely in the application, but only
 *   when the scheduler is not running."  The vendor names no error code, so
 *   none is raised: hdGetDoublev / hdGetFloatv / hdGetIntegerv /
 *   hdGetBooleanv / hdGetString / hdCheckCalibration (a query of the device:
 *   Calibration.c makes it through the scheduler once that runs) from a thread
 *   other than the scheduler's while it runs are counted
 *   (hdStandinAppThreadQueries, the report's "app_thread_queries").
 *   hdGetError, hdGetErrorString, hdGetCurrentDevice, hdIsEnabled and
 *   hdGetSchedulerTimeStamp are not counted (not device state queries).
 *   Not modelled: the amplifiers' recovery after an HD_EXCEEDED_* error,
 *   "Whenever an HD_EXCEEDED error occurs, the device amplifiers will toggle and
 *   then ramp to normal output" (ProgGuide "No Forces"; HD_FORCE_RAMPING_RATE,
 *   Ref Table A-9, N/s, "the rate that the device ramps up forces when the
 *   scheduler is started or after an error"): here the errored frame outputs
 *   zero and the next one is output in full.  Nor does a query outside a frame
 *   return the last frame's snapshot: it reads the live plant.
 *
 * Servo watchdog.  OH ErrorHandling/ErrorHandling.c, SimulateTimeoutCallback:
 *   "Performs a sleep in the servo loop thread, which will cause the hardware
 *   to be disable itself, since it needs frequent updates to stay alive";
 *   SimulateTimeout: "the hardware typically has support for a watchdog that
 *   ensures that the device is being updated at regular intervals" and
 *   "Forces should stop momentarily then reappear"; its help text: "T:
 *   Simulate a timeout, which will cause a device fault."  Device errors "are
 *   typically recovered automatically by HDAPI" (same file, header), so the
 *   fault is not latched here.  Model: the device is updated by every
 *   outermost hdEndFrame and by the end of every scheduler tick (the servo
 *   loop thread talks to the device each tick; a callback that blocks it
 *   stops the updates).  While the device is initialized, HD_FORCE_OUTPUT is
 *   on and the scheduler runs, a gap longer than the budget -- measured at
 *   each tick start, tick end and commit, and by hdStandinGetOutput -- trips
 *   it: the motors output zero from budget seconds after the last update (the
 *   plant is integrated that way), HD_DEVICE_FAULT (internal
 *   HD_STANDIN_WATCHDOG_INTERNAL) is pushed once per trip, and output returns
 *   after updates have come regularly (gaps <= budget) for the recovery time.
 *   Budget 10 ms and recovery 100 ms are ASSUMPTIONS (hdStandinSetWatchdog,
 *   HD_STANDIN_WATCHDOG).  Note OH usr/share/3DTouch/libsrc/HDU/hduError.cpp:
 *   hduIsSchedulerError() is true for HD_COMM_ERROR, HD_COMM_CONFIG_ERROR,
 *   HD_TIMER_ERROR, HD_INVALID_PRIORITY, HD_SCHEDULER_FULL -- not for
 *   HD_DEVICE_FAULT, so the vendor examples keep servoing through it.
 *
 * Calibration.  OH include/HD/hdDefines.h (codes and styles) and hdDevice.h
 *   (hdCheckCalibration, hdUpdateCalibration); OH Calibration/Calibration.c
 *   reads HD_CALIBRATION_STYLE with hdGetIntegerv and says "For other devices
 *   that require inkwell reset, such as the PHANToM Omni, calibration is
 *   successfully performed whenever the device is put into the inkwell";
 *   OH_Ref.pdf ch. 2: "The PHANTOM Omni haptic device supports inkwell
 *   calibration", hdUpdateCalibration errors: "HD_DEVICE_FAULT if the
 *   calibration type could not be performed on the device"; OH_Ref
 *   hlUpdateCalibration: "Calibration of the haptic device is a two-stage
 *   process ... For the PHANTOM Omni, new calibration data is found when the
 *   stylus is inserted into the inkwell ... Once valid calibration has been
 *   found, next hlUpdateCalibration() is called to flush that data";
 *   OH_ProgGuide 5-9: "The scheduler typically needs to be running for this
 *   form of calibration to succeed.  This calibration persists from session
 *   to session."  The public driver bharatm11/Geomagic_Touch_ROS_Drivers
 *   omni_common/src/omni_state.cpp (HHD_Auto_Calibration) loops: manual input
 *   -> prompt for the inkwell; NEEDS_UPDATE -> hdUpdateCalibration.  Model:
 *   styles = HD_CALIBRATION_INKWELL; NEEDS_MANUAL_INPUT becomes NEEDS_UPDATE
 *   at a scheduler tick while HD_CURRENT_INKWELL_SWITCH reads 1;
 *   hdUpdateCalibration(HD_CALIBRATION_INKWELL) then makes it OK (no effect,
 *   no error, in the other states); another style raises HD_DEVICE_FAULT.
 *   Until OK, joint angles (and so position, velocity and the Jacobian used
 *   for HD_CURRENT_FORCE) are off by HD_STANDIN_CAL_OFFSET_RAD (ASSUMPTION:
 *   "if the device is not calibrated, then the software may believe the
 *   device position is in the corner of the workspace", OH_Ref ch. 2).  The
 *   inkwell switch polarity of a real Touch is not documented; 1 = stylus in.
 *
 * Motor temperature.  OH PreventWarmMotors/PreventWarmMotors.c reads
 *   hdGetDoublev(HD_MOTOR_TEMPERATURE) for HD_OUTPUT_DOF motors: "All
 *   temperature values are normalized between room temperature and the
 *   overheat temperature", and HD_NOMINAL_MAX_CONTINUOUS_FORCE is the force
 *   the "device can operate continuously at ... without overheating";
 *   OH_Ref Table A-5: "0(coldest) to 1(warmest)"; Table A-15 HD_WARM_MOTORS:
 *   "One or more of the device motors are warm.  Wait until the motors cool
 *   before commanding forces again"; OH ErrorHandling.c's main loop turns
 *   forces off "while HDAPI is reporting the warm motors case" and back on
 *   when hdGetError reports nothing, so the error is raised every frame while
 *   warm, whether or not force output is on.  Model (per motor, r = |applied
 *   torque| / (continuous force x 0.135 m)): heating only above the
 *   continuous rating, dT/dt = max(r^2-1,0)/(((peak/cont)^2-1) t_peak) -
 *   T/tau_cool; warm at T >= 1 (motors output zero), clear when all T <
 *   clear.  The model itself (its form, heating only above the continuous
 *   rating, the warm threshold T >= 1 cutting the output, the hysteresis) and
 *   t_peak 20 s, tau_cool 60 s, clear 0.5 are ASSUMPTIONS (hdStandinSetThermal,
 *   HD_STANDIN_THERMAL): no public source describes how a Touch's motors heat
 *   or what the library does at the warm threshold beyond raising the error.
 *
 * Device safety -- force impulse and velocity.  OH_Ref Table A-9 (set) / A-5 (get):
 *   HD_SOFTWARE_VELOCITY_LIMIT in mm/s; HD_SOFTWARE_FORCE_IMPULSE_LIMIT in
 *   N/ms, "the maximum change in magnitude and direction calculated by taking
 *   the difference between the current and last commanded force"; Table A-10:
 *   both are also hdEnable/hdDisable capabilities; Table A-15:
 *   HD_EXCEEDED_MAX_FORCE_IMPULSE / HD_EXCEEDED_MAX_VELOCITY are "Device
 *   warning"s.  OH ErrorHandling.c SimulateKick: "The HDAPI should detect the
 *   kick using either its velocity or force impulse detection."  The defaults
 *   1200 mm/s and 4 N/ms are ASSUMPTIONS: no verifiable public source gives the
 *   Touch's values.  Model, at each outermost hdEndFrame: the impulse is
 *   max(|F - F_prev|, |tau - tau_prev| / TORQUE_ARM) over the nominal servo
 *   period in ms (prev = the previous frame's request as sent: F = 0 when the
 *   joint torque overrode it); the velocity is |HD_CURRENT_VELOCITY| now,
 *   checked only while force output is on.  An exceeded limit zeroes that
 *   frame's output and raises the error.  The amplifiers' ramp back after an
 *   error (ProgGuide "No Forces") is not modelled.
 *
 * Servo rate.  OH_Ref Table A-6: HD_UPDATE_RATE "the average update rate of
 *   the device, i.e. the number of updates that the scheduler performs per
 *   second", HD_INSTANTANEOUS_UPDATE_RATE "I/T where T is the time in seconds
 *   since the last update" (both HDint there; the OH ServoLoopRate example and
 *   OH_ProgGuide read the latter with hdGetDoublev, so both getters answer);
 *   the public driver Carrot404/Touch_ROS_Drivers_Applications
 *   touch_driver/src/touch_driver/GeomagicProxy.cpp: "hdrate varies with time
 *   700-900" (next to hdGetDoublev(HD_UPDATE_RATE)).  Both are measured here
 *   (HD_UPDATE_RATE over 1 s windows), the nominal rate before the first tick.
 *   hdStandinSetRateJitter / HD_STANDIN_RATE draw each tick's period.
 *   hdGetSchedulerTimeStamp: "Get the time in seconds since the start of the
 *   frame" (OH hdScheduler.h), "since the start of the servo loop tick" (OH_Ref
 *   3-1).  hdWaitForCompletion(HD_WAIT_CHECK_STATUS) "returns whether the
 *   scheduler operation for the given handle is still scheduled" (OH
 *   hdScheduler.h); the examples poll it to see that the servo callback ended.
 *
 * ASSUMPTIONS -- figures and behaviours no public source gives (the same table in docs/standin.md)
 * ------------------------------------------------------------------------------------------------
 *  what                                   value                    settable
 *  TORQUE_ARM: joint torque limit =       0.135 m (link length)    no (#define TORQUE_ARM)
 *    HD_NOMINAL_MAX_FORCE x arm; joint
 *    torque -> force for the impulse
 *  a frame over the force limit outputs   zero for that frame      no
 *    zero (the Ref documents the error and
 *    HD_MAX_FORCE_CLAMPING "clamp the
 *    overall force output magnitude to the
 *    maximum achievable", Table A-10; the
 *    ProgGuide says the amplifiers "toggle
 *    and then ramp"); no clamping modelled
 *  no ramp back after HD_EXCEEDED_*        next frame in full       no
 *  HD_SOFTWARE_VELOCITY_LIMIT default     1200 mm/s                hdSetDoublev, per session
 *  HD_SOFTWARE_FORCE_IMPULSE_LIMIT        4 N/ms (per nominal      hdSetDoublev, per session
 *    default, and its reading per ms        servo period)
 *  servo watchdog budget / recovery       10 ms / 100 ms           hdStandinSetWatchdog,
 *                                                                  HD_STANDIN_WATCHDOG
 *  thermal model (I^2 above the           t_peak 20 s, tau_cool    hdStandinSetThermal,
 *    continuous rating, first order)        60 s, clear 0.5        HD_STANDIN_THERMAL
 *  warm motors (T >= 1) cut the output    output zero until every  no
 *    and raise HD_WARM_MOTORS every frame   T < clear
 *  calibration error while not OK         HD_STANDIN_CAL_OFFSET_   no (#define)
 *                                           RAD (0.15,-0.12,0.10) rad
 *  inkwell switch polarity                1 = stylus in            hdStandinSetInkwell
 *  servo thread priority                  SCHED_FIFO 80            HD_STANDIN_SCHED_PRIORITY
 *  second hdStartScheduler while running  HD_INVALID_OPERATION     no
 *  frames while the scheduler is stopped  no one-frame limit       no
 *  a rejected (HD_ILLEGAL_BEGIN) begin    opens no frame: sets     no
 *                                           HD_FRAME_ERROR, its end
 *                                           HD_ILLEGAL_END
 *  joint torque override, order           either order overrides   no
 *  frame-restricted sets                  HD_CURRENT_FORCE,        no
 *                                           HD_CURRENT_JOINT_TORQUE
 *                                           only (not the limits)
 *  app-thread state queries while the     counted, no HD error     no
 *    scheduler runs
 */
#define _GNU_SOURCE
#include "hd_standin.h"

#include <ctype.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <time.h>
#include <unistd.h>

#define TORQUE_ARM 0.135      /* m, ASSUMPTION: joint torque limit = max force * this */
#define DEV_HANDLE 1u
#define MAX_CB 32
#define ERR_STACK 64
#define MAX_INJECT 16
#define FORCE_TOL 1e-6

/* defaults of the modelled device behaviours (see the header comment; ASSUMPTION = no public figure) */
#define WD_BUDGET_S 0.010          /* ASSUMPTION */
#define WD_RECOVER_S 0.100         /* ASSUMPTION */
#define TH_PEAK_S 20.0             /* ASSUMPTION: time to overheat at peak force, no cooling */
#define TH_COOL_S 60.0             /* ASSUMPTION: cooling time constant */
#define TH_CLEAR 0.5               /* ASSUMPTION: warm clears when every motor is below this */
#define VEL_LIMIT_MM_S 1200.0      /* ASSUMPTION: no verifiable public figure */
#define IMPULSE_LIMIT_N_MS 4.0     /* ASSUMPTION: N per ms (per nominal servo period) */
#define TRACE_CAP_ROWS 1200000u    /* 20 minutes at 1 kHz */
static const double CAL_OFFSET[3] = HD_STANDIN_CAL_OFFSET_RAD;
#define CAL_STYLES HD_CALIBRATION_INKWELL
static const char MODEL_TYPE[] = "Touch";
static const char SERIAL_NUMBER[] = "STANDIN-00000000";
static const char VENDOR[] = "3D Systems (hd_standin simulation)";
static const char HD_VERSION_STR[] = "3.00.66";
static const char DRIVER_VERSION[] = "hd_standin";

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
    unsigned long long watchdog_trips, warm_episodes, warm_frames, impulse_errors, velocity_errors;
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
    /* calibration (persists across sessions) */
    HDenum cal_state;
    int inkwell;
    double gimbal[3];
    /* servo watchdog */
    double wd_budget, wd_recover;     /* s; budget 0 = off */
    double wd_last_feed;              /* CLOCK_MONOTONIC s of the last device update; <0 unset */
    double wd_ok_since;               /* while tripped: start of regular updates; <0 none */
    double wd_cut_t;                  /* while tripped: when the motors were cut */
    int wd_tripped;
    int sched_running;                /* the scheduler runs (mirror, under dev_mu) */
    /* one frame per device per scheduler tick (HD_ONE_FRAME_LIMIT) */
    int one_frame_limit;              /* the capability, on after hdInitDevice */
    unsigned long long tick_id;       /* number of the scheduler tick under way (run_tick) */
    unsigned long long done_tick;     /* tick in which the last outermost frame was completed */
    int done_valid;                   /* done_tick is of this scheduler run */
    /* state queries from a thread other than the scheduler's while it runs */
    pthread_t servo_tid;              /* the scheduler thread, once it has started */
    int servo_tid_set;
    unsigned long long app_queries;
    HDenum app_first_query;           /* parameter of the first one (0: none) */
    /* motor temperature (persists across sessions) */
    double temp[3];
    double th_peak, th_cool, th_clear;
    int warm;
    /* software safety limits (per session) */
    double vel_limit, impulse_limit;  /* mm/s, N/ms */
    int vel_check, impulse_check;
    double prev_req_force[3], prev_req_torque_mNm[3];
    /* measured servo rate */
    double tick_t_last, inst_rate, avg_rate, win_t0;
    unsigned long long win_ticks;
    /* per-frame trace ($HD_STANDIN_TRACE) */
    struct TraceRow *trace;
    size_t trace_cap, trace_n;
    unsigned long long trace_dropped;
    char trace_path[4096];
} Device;

typedef struct TraceRow {
    double t;
    unsigned long long frame;
    double req_tau[3], req_f[3], applied[3];
} TraceRow;

static pthread_mutex_t dev_mu = PTHREAD_MUTEX_INITIALIZER;
static Device dev;
static int dev_defaults_done = 0;

/* touch3.JOINT_RANGES: bounds on touch3.limit_coords(q) = (q1, q2, q3 - q2), i.e. waist,
 * shoulder and the elbow's angle *relative* to link 1 (the elbow joint of the public URDFs:
 * bharatm11/Geomagic_Touch_ROS_Drivers omni_description/urdf/omni.urdf limits, its
 * omni_state.cpp joint map elbow = q3 - q2), not on the absolute q3 */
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
    dev.geo[0] = 0.135; dev.geo[1] = 0.135; dev.geo[2] = 0.0; dev.geo[3] = -0.14;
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
    dev.cal_state = HD_CALIBRATION_OK;
    dev.inkwell = 0;
    dev.gimbal[0] = dev.gimbal[1] = dev.gimbal[2] = 0.0;
    dev.wd_budget = WD_BUDGET_S;
    dev.wd_recover = WD_RECOVER_S;
    dev.wd_last_feed = dev.wd_ok_since = dev.wd_cut_t = -1.0;
    dev.wd_tripped = 0;
    dev.one_frame_limit = 1;
    dev.done_valid = 0;
    dev.app_queries = 0;
    dev.app_first_query = 0;
    dev.temp[0] = dev.temp[1] = dev.temp[2] = 0.0;
    dev.th_peak = TH_PEAK_S;
    dev.th_cool = TH_COOL_S;
    dev.th_clear = TH_CLEAR;
    dev.warm = 0;
    dev.vel_limit = VEL_LIMIT_MM_S;
    dev.impulse_limit = IMPULSE_LIMIT_N_MS;
    dev.vel_check = dev.impulse_check = 1;
    dev.tick_t_last = dev.inst_rate = dev.avg_rate = dev.win_t0 = -1.0;
    dev.win_ticks = 0;
    free(dev.trace);
    dev.trace = NULL;
    dev.trace_cap = dev.trace_n = 0;
    dev.trace_dropped = 0;
    dev.trace_path[0] = '\0';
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

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + (int64_t)ts.tv_nsec;
}

/* start of the current scheduler tick (or, scheduler stopped, of the current outermost frame),
 * CLOCK_MONOTONIC ns; 0 = none yet.  Atomic: read by hdGetSchedulerTimeStamp without a lock. */
static int64_t ts_ref_ns = 0;
/* the nominal servo rate (hdSetSchedulerRate), Hz; written under sch_mu, read atomically */
static unsigned long rate_hz = 1000;

/* touch3.fk, m: OpenHaptics device frame (x right, y up, z toward the user: OpenHaptics_Ref
 * table A-1, HD_CURRENT_POSITION); (0, y0, z0) is the shoulder, the arm reaches toward the user */
static void fk(const double *q, double *x)
{
    const double l1 = dev.geo[0], l2 = dev.geo[1], y0 = dev.geo[2], z0 = dev.geo[3];
    double rho = l1 * cos(q[1]) + l2 * sin(q[2]);
    double h = l1 * sin(q[1]) - l2 * cos(q[2]);
    x[0] = -sin(q[0]) * rho;
    x[1] = y0 + h;
    x[2] = z0 + cos(q[0]) * rho;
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
    J[2][0] = -s1 * rho; J[2][1] = -c1 * l1 * s2; J[2][2] = c1 * l2 * c3;
}

/* the motors would output the held torque, but for the watchdog */
static int output_raw_on_locked(void)
{
    return dev.initialized && dev.force_enabled && !dev.fault && !dev.warm;
}

static int output_on_locked(void)
{
    return output_raw_on_locked() && !dev.wd_tripped;
}

static int watchdog_armed_locked(void)
{
    return dev.initialized && dev.force_enabled && dev.sched_running && !dev.fault &&
           dev.wd_budget > 0.0;
}

/* the held torque as the motors output it, the watchdog's trip flag included */
static void held_torque_locked(double *tau)
{
    if (!output_on_locked()) {
        tau[0] = tau[1] = tau[2] = 0.0;
        return;
    }
    memcpy(tau, dev.motor_tau, sizeof dev.motor_tau);
}

/* joint torque the motors apply now (N m): the one computed at the last
 * commit, held; zero when output is off, faulted, warm, or the watchdog has
 * cut it (also a gap not yet noticed by the scheduler: a blocked servo thread) */
static void motor_torque_locked(double *tau)
{
    held_torque_locked(tau);
    if (watchdog_armed_locked() && dev.wd_last_feed >= 0.0 &&
        now_s() - dev.wd_last_feed > dev.wd_budget)
        tau[0] = tau[1] = tau[2] = 0.0;
}

/* the joint angles the device believes (encoders + calibration error), rad */
static void believed_q_locked(const double *q, double *qb)
{
    int off = dev.cal_state != HD_CALIBRATION_OK;
    for (int j = 0; j < 3; j++)
        qb[j] = q[j] + (off ? CAL_OFFSET[j] : 0.0);
}

/* at a commit: tau = J(q)^T F + tau_joint at the joint angles the device believes now (the
 * device maps a Cartesian force with its own kinematics and encoder readings); F is already zero
 * when the frame's joint torque overrode it (hdEndFrame) */
static void commit_motor_torque_locked(void)
{
    double J[3][3], qb[3];
    believed_q_locked(dev.q, qb);
    jacobian(qb, J);
    for (int j = 0; j < 3; j++) {
        double s = 0.0;
        for (int i = 0; i < 3; i++)
            s += J[i][j] * dev.force[i];
        dev.motor_tau[j] = s + 1e-3 * dev.torque_mNm[j];
    }
    memcpy(dev.out_q, qb, sizeof qb);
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
    /* joint stops on c = touch3.limit_coords(q) = (q1, q2, q3 - q2): a spring-damper force
     * s_k on c_k outside [Q_LO_k, Q_HI_k] acts on the joints as (dc/dq)' s, so the elbow stop
     * pushes q3 by +s_2 and q2 by -s_2 */
    const double c[3] = {q[0], q[1], q[2] - q[1]};
    const double cd[3] = {qd[0], qd[1], qd[2] - qd[1]};
    double s[3];
    for (int k = 0; k < 3; k++) {
        s[k] = 0.0;
        if (c[k] < Q_LO[k])
            s[k] = K_STOP * (Q_LO[k] - c[k]) - C_STOP * cd[k];
        else if (c[k] > Q_HI[k])
            s[k] = K_STOP * (Q_HI[k] - c[k]) - C_STOP * cd[k];
    }
    const double ts[3] = {s[0], s[1] - s[2], s[2]};
    double r[3];
    for (int j = 0; j < 3; j++)
        r[j] = tau[j] + ts[j] - Cqd[j] - th[6 + j] * qd[j] - G[j];
    qdd[0] = r[0] / M11;
    double det = a2 * a4 - M23 * M23;                 /* > 0 (set_model checks) */
    qdd[1] = (a4 * r[1] - M23 * r[2]) / det;
    qdd[2] = (a2 * r[2] - M23 * r[1]) / det;
}

static void note_event_locked(const char *what, int injection);

/* warm-motor state from the temperatures (hysteresis: warm at T >= 1, clear when all < clear) */
static void warm_update_locked(void)
{
    double tmax = fmax(dev.temp[0], fmax(dev.temp[1], dev.temp[2]));
    if (!dev.warm && tmax >= 1.0) {
        dev.warm = 1;
        if (dev.initialized) {
            dev.st.warm_episodes++;
            note_event_locked("HD_WARM_MOTORS", 0);
        }
    } else if (dev.warm && tmax < dev.th_clear) {
        dev.warm = 0;
    }
}

/* motor temperatures over h seconds at motor torque tau (N m), exact for constant tau:
 * dT/dt = max(r^2 - 1, 0) / (kp * t_peak) - T / tau_cool, r = |tau| / tau_cont,
 * kp = (peak / cont)^2 - 1 (so that T reaches 1 after t_peak at peak torque, without cooling) */
static void thermal_step_locked(double h, const double *tau)
{
    double tc = dev.max_cont_force * TORQUE_ARM;
    double kp = dev.max_cont_force > 0.0 ? (dev.max_force / dev.max_cont_force) *
                (dev.max_force / dev.max_cont_force) - 1.0 : 0.0;
    if (!(kp > 0.0))
        kp = 1.0;
    double decay = exp(-h / dev.th_cool);
    for (int j = 0; j < 3; j++) {
        double r = tc > 0.0 ? fabs(tau[j]) / tc : 0.0;
        double x = r * r - 1.0;
        double tss = x > 0.0 ? x / (kp * dev.th_peak) * dev.th_cool : 0.0;
        dev.temp[j] = tss + (dev.temp[j] - tss) * decay;
    }
    warm_update_locked();
}

/* advance the plant by dt (s): RK4, substeps <= 1 ms, motor torque tau_in held (zero once the
 * motors become warm); the motor temperatures follow */
static void advance_tau_locked(double dt, const double *tau_in)
{
    if (!(dt > 0.0))
        return;
    int n = (int)ceil(dt / 1e-3 - 1e-9);
    if (n < 1)
        n = 1;
    double h = dt / n;
    for (int k = 0; k < n; k++) {
        double tau[3] = {0.0, 0.0, 0.0};
        if (!dev.warm)
            memcpy(tau, tau_in, sizeof tau);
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
        thermal_step_locked(h, tau);
    }
}

/* advance the plant by dt (s) with the motors' held torque (no watchdog: the servo loop is not
 * involved, e.g. hdStandinAdvance) */
static void advance_locked(double dt)
{
    double tau[3];
    held_torque_locked(tau);
    advance_tau_locked(dt, tau);
}

/* scheduler tick: integrate from the last tick to t_now (at most 100 ms); the motors output the
 * held torque until the watchdog cuts them (budget after the last device update) */
static void integrate_locked(double t_now)
{
    if (dev.t_phys < 0.0) {
        dev.t_phys = t_now;
        return;
    }
    double t0 = dev.t_phys;
    double dt = t_now - t0;
    dev.t_phys = t_now;
    if (!(dt > 0.0))
        return;
    if (dt > 0.1)
        dt = 0.1;
    double tau[3] = {0.0, 0.0, 0.0}, zero[3] = {0.0, 0.0, 0.0};
    if (output_raw_on_locked())
        memcpy(tau, dev.motor_tau, sizeof tau);
    double cut = INFINITY;                   /* absolute time the motors are (were) cut */
    if (dev.wd_tripped)
        cut = dev.wd_cut_t;
    else if (watchdog_armed_locked() && dev.wd_last_feed >= 0.0)
        cut = dev.wd_last_feed + dev.wd_budget;
    double tcut = cut - t0;
    if (tcut >= dt) {
        advance_tau_locked(dt, tau);
    } else {
        if (tcut > 0.0)
            advance_tau_locked(tcut, tau);
        advance_tau_locked(dt - fmax(tcut, 0.0), zero);
    }
}

/* Servo watchdog check at time `now` (tick start/end, commit); `feed`: this is a device update.
 * A gap > budget while armed trips it (one HD_DEVICE_FAULT per trip, not latched); regular
 * updates for the recovery time restore the output. */
static void wd_check_locked(double now, int feed)
{
    if (!watchdog_armed_locked()) {
        dev.wd_tripped = 0;
        dev.wd_ok_since = -1.0;
        dev.wd_last_feed = now;
        return;
    }
    double gap = dev.wd_last_feed < 0.0 ? 0.0 : now - dev.wd_last_feed;
    if (gap > dev.wd_budget) {
        if (!dev.wd_tripped) {
            dev.wd_tripped = 1;
            dev.wd_cut_t = dev.wd_last_feed + dev.wd_budget;
            dev.st.watchdog_trips++;
            push_error(HD_DEVICE_FAULT, HD_STANDIN_WATCHDOG_INTERNAL, DEV_HANDLE);
            note_event_locked("watchdog", 0);
        }
        dev.wd_ok_since = -1.0;
    } else if (dev.wd_tripped) {
        if (dev.wd_ok_since < 0.0)
            dev.wd_ok_since = now;
        else if (now - dev.wd_ok_since >= dev.wd_recover) {
            dev.wd_tripped = 0;
            dev.wd_ok_since = -1.0;
        }
    }
    if (feed)
        dev.wd_last_feed = now;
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

/* an event: remember it for the report; the first injection splits the command windows
 * (the device's own events -- watchdog, warm motors -- do not) */
static void note_event_locked(const char *what, int injection)
{
    Stats *st = &dev.st;
    if (injection && st->event_frame < 0) {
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
    note_event_locked(what, 1);
}

static void raise_injected_locked(HDerror code)
{
    char what[24];
    error_what(code, what, sizeof what);
    note_event_locked(what, 1);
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

/* ------------------------------------------------------------ servo rate jitter */
/* a leaf lock: taken last, never while waiting for another */
static pthread_mutex_t jit_mu = PTHREAD_MUTEX_INITIALIZER;
static double jit_min_hz = 0.0, jit_max_hz = 0.0;      /* 0: off */
static uint64_t jit_state = 0x9E3779B97F4A7C15ull;
#define JIT_DEFAULT_SEED 0x2545F4914F6CDD1Dull

static void rate_jitter_get(double *mn, double *mx)
{
    pthread_mutex_lock(&jit_mu);
    *mn = jit_min_hz;
    *mx = jit_max_hz;
    pthread_mutex_unlock(&jit_mu);
}

static int rate_jitter_valid(double mn, double mx)
{
    return (mn == 0.0 && mx == 0.0) ||
           (isfinite(mn) && isfinite(mx) && mn >= 1.0 && mn <= mx && mx <= 10000.0);
}

static void rate_jitter_set(double mn, double mx, unsigned long long seed)
{
    pthread_mutex_lock(&jit_mu);
    jit_min_hz = mn;
    jit_max_hz = mx;
    jit_state = seed ? (uint64_t)seed : JIT_DEFAULT_SEED;
    pthread_mutex_unlock(&jit_mu);
}

/* the next tick's period (ns): uniform in [1/max, 1/min] with jitter, else 1/rate */
static long next_period_ns(unsigned long rate)
{
    long ns = (long)(1000000000UL / (rate ? rate : 1000));
    pthread_mutex_lock(&jit_mu);
    if (jit_min_hz > 0.0) {
        uint64_t x = jit_state;              /* xorshift64* */
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        jit_state = x;
        double u = (double)((x * 0x2545F4914F6CDD1Dull) >> 11) * (1.0 / 9007199254740992.0);
        double lo = 1.0 / jit_max_hz, hi = 1.0 / jit_min_hz;
        ns = (long)(1e9 * (lo + u * (hi - lo)));
    }
    pthread_mutex_unlock(&jit_mu);
    return ns > 0 ? ns : 1;
}

static const char *calibration_name(HDenum c)
{
    switch (c) {
    case HD_CALIBRATION_OK: return "ok";
    case HD_CALIBRATION_NEEDS_UPDATE: return "needs_update";
    case HD_CALIBRATION_NEEDS_MANUAL_INPUT: return "needs_manual_input";
    default: return "unknown";
    }
}

/* ------------------------------------------------- the other environment variables */
typedef struct {
    int wd_set; double wd_budget, wd_recover;
    int cal_set; HDenum cal;
    int th_set; double th_peak, th_cool, th_clear;
    int rate_set; double rate_min, rate_max; unsigned long long rate_seed;
    int init_err_set; HDerror init_err; int init_internal;
} EnvConfig;

/* a list of up to `max` comma-separated finite numbers filling the whole string; the count or -1 */
static int parse_numbers(const char *s, char sep, double *out, int max)
{
    int n = 0;
    const char *p = s;
    for (;;) {
        char *end = NULL;
        errno = 0;
        double v = strtod(p, &end);
        if (end == p || errno || !isfinite(v) || n == max)
            return -1;
        out[n++] = v;
        while (isspace((unsigned char)*end))
            end++;
        if (*end == '\0')
            return n;
        if (*end != sep)
            return -1;
        p = end + 1;
    }
}

/* parse the environment; 1, or 0 with spec_error set to the reason */
static int parse_env_config(EnvConfig *c)
{
    memset(c, 0, sizeof *c);
    const char *v = getenv("HD_STANDIN_WATCHDOG");
    if (v && *v) {
        double x[2];
        if (ieq(v, "off")) {
            c->wd_set = 1;
            c->wd_budget = 0.0;
            c->wd_recover = WD_RECOVER_S;
        } else if (parse_numbers(v, ',', x, 2) == 2 && x[0] >= 0.0 && x[0] <= 10000.0 &&
                   x[1] >= 0.0 && x[1] <= 60000.0) {
            c->wd_set = 1;
            c->wd_budget = 1e-3 * x[0];
            c->wd_recover = 1e-3 * x[1];
        } else {
            snprintf(spec_error, sizeof spec_error, "HD_STANDIN_WATCHDOG=%.60s: expected "
                     "BUDGET_MS,RECOVER_MS (e.g. 10,100; 0 <= budget <= 10000, 0 <= recover <= "
                     "60000) or off", v);
            return 0;
        }
    }
    v = getenv("HD_STANDIN_CALIBRATION");
    if (v && *v) {
        c->cal_set = 1;
        if (ieq(v, "ok"))
            c->cal = HD_CALIBRATION_OK;
        else if (ieq(v, "needs_update"))
            c->cal = HD_CALIBRATION_NEEDS_UPDATE;
        else if (ieq(v, "needs_manual_input"))
            c->cal = HD_CALIBRATION_NEEDS_MANUAL_INPUT;
        else {
            snprintf(spec_error, sizeof spec_error, "HD_STANDIN_CALIBRATION=%.60s: expected ok, "
                     "needs_update or needs_manual_input", v);
            return 0;
        }
    }
    v = getenv("HD_STANDIN_THERMAL");
    if (v && *v) {
        double x[3] = {0.0, 0.0, TH_CLEAR};
        int n = parse_numbers(v, ',', x, 3);
        if ((n == 2 || n == 3) && x[0] > 0.0 && x[1] > 0.0 && x[2] > 0.0 && x[2] < 1.0) {
            c->th_set = 1;
            c->th_peak = x[0];
            c->th_cool = x[1];
            c->th_clear = x[2];
        } else {
            snprintf(spec_error, sizeof spec_error, "HD_STANDIN_THERMAL=%.60s: expected "
                     "T_PEAK_S,TAU_COOL_S[,CLEAR] (> 0, > 0, 0 < CLEAR < 1)", v);
            return 0;
        }
    }
    v = getenv("HD_STANDIN_RATE");
    if (v && *v) {
        if (ieq(v, "off")) {
            c->rate_set = 1;
        } else {
            char buf[64];
            snprintf(buf, sizeof buf, "%s", v);
            char *colon = strchr(buf, ':');
            unsigned long long seed = 0;
            int ok = strlen(v) < sizeof buf;
            if (ok && colon) {
                char *end = NULL;
                *colon = '\0';
                errno = 0;
                seed = strtoull(colon + 1, &end, 10);
                ok = !errno && end != colon + 1 && *end == '\0';
            }
            double x[2];
            ok = ok && parse_numbers(buf, '-', x, 2) == 2 && rate_jitter_valid(x[0], x[1]) &&
                 x[0] > 0.0;
            if (!ok) {
                snprintf(spec_error, sizeof spec_error, "HD_STANDIN_RATE=%.60s: expected "
                         "MIN_HZ-MAX_HZ[:SEED] (1 <= MIN <= MAX <= 10000, e.g. 700-1000) or off", v);
                return 0;
            }
            c->rate_set = 1;
            c->rate_min = x[0];
            c->rate_max = x[1];
            c->rate_seed = seed;
        }
    }
    v = getenv("HD_STANDIN_INIT_ERROR");
    if (v && *v) {
        char buf[64];
        int ok = strlen(v) < sizeof buf;
        snprintf(buf, sizeof buf, "%s", v);
        char *colon = strchr(buf, ':');
        long internal = -1;
        if (ok && colon) {
            char *end = NULL;
            *colon = '\0';
            errno = 0;
            internal = strtol(colon + 1, &end, 10);
            ok = !errno && end != colon + 1 && *end == '\0' && internal >= INT_MIN &&
                 internal <= INT_MAX;
        }
        InjectItem it = {0, 0, 0, 0.0, 0};
        ok = ok && parse_what(buf, &it) && it.kind == INJ_ERROR;
        if (!ok) {
            snprintf(spec_error, sizeof spec_error, "HD_STANDIN_INIT_ERROR=%.60s: expected "
                     "CODE[:INTERNAL] (CODE: 0x0302, 770 or HD_COMM_ERROR; INTERNAL: an integer)", v);
            return 0;
        }
        c->init_err_set = 1;
        c->init_err = it.code;
        c->init_internal = (int)internal;
    }
    return 1;
}

/* ------------------------------------------------------------ per-frame trace */
static void trace_record_locked(double t)
{
    if (!dev.trace)
        return;
    if (dev.trace_n >= dev.trace_cap) {
        dev.trace_dropped++;
        return;
    }
    TraceRow *r = &dev.trace[dev.trace_n++];
    r->t = t;
    r->frame = dev.st.frames;
    memcpy(r->req_tau, dev.pend_torque_mNm, sizeof r->req_tau);
    memcpy(r->req_f, dev.pend_force, sizeof r->req_f);
    held_torque_locked(r->applied);
}

/* write rows to path as CSV (temporary file renamed); 1 or 0.  No lock needed: the rows were
 * detached from the device. */
static int write_trace(const char *path, const TraceRow *rows, size_t n)
{
    char tmp[4200];
    snprintf(tmp, sizeof tmp, "%s.tmp%ld", path, (long)getpid());
    FILE *f = fopen(tmp, "w");
    if (!f)
        return 0;
    fprintf(f, "t_s,frame,req_tau1_mNm,req_tau2_mNm,req_tau3_mNm,req_f1_N,req_f2_N,req_f3_N,"
            "applied_tau1_Nm,applied_tau2_Nm,applied_tau3_Nm\n");
    for (size_t i = 0; i < n; i++) {
        const TraceRow *r = &rows[i];
        fprintf(f, "%.9f,%llu,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g\n", r->t,
                r->frame, r->req_tau[0], r->req_tau[1], r->req_tau[2], r->req_f[0], r->req_f[1],
                r->req_f[2], r->applied[0], r->applied[1], r->applied[2]);
    }
    int ok = fflush(f) == 0;
    ok &= fclose(f) == 0;
    if (!ok || rename(tmp, path) != 0) {
        unlink(tmp);
        return 0;
    }
    return 1;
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
    fprintf(f, "  \"watchdog_trips\": %llu,\n  \"watchdog_budget_s\": %.17g,\n"
            "  \"watchdog_recover_s\": %.17g,\n  \"watchdog_tripped\": %s,\n",
            st->watchdog_trips, dev.wd_budget, dev.wd_recover, dev.wd_tripped ? "true" : "false");
    fprintf(f, "  \"warm_episodes\": %llu,\n  \"warm_frames\": %llu,\n"
            "  \"impulse_errors\": %llu,\n  \"velocity_errors\": %llu,\n",
            st->warm_episodes, st->warm_frames, st->impulse_errors, st->velocity_errors);
    json_vec(f, "motor_temperature", dev.temp, 3);
    fprintf(f, "  \"calibration\": \"%s\",\n", calibration_name(dev.cal_state));
    double jmin, jmax;
    rate_jitter_get(&jmin, &jmax);
    if (jmin > 0.0)
        fprintf(f, "  \"rate_jitter_hz\": [%.17g, %.17g],\n", jmin, jmax);
    else
        fprintf(f, "  \"rate_jitter_hz\": null,\n");
    fprintf(f, "  \"app_thread_queries\": %llu,\n", dev.app_queries);
    if (dev.app_queries)
        fprintf(f, "  \"first_app_thread_query\": \"0x%04x\",\n", dev.app_first_query);
    else
        fprintf(f, "  \"first_app_thread_query\": null,\n");
    fprintf(f, "  \"trace_rows\": %llu,\n  \"trace_dropped\": %llu,\n",
            (unsigned long long)dev.trace_n, dev.trace_dropped);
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

/* A state query made from a thread other than the scheduler's while the scheduler runs (see
 * "Thread rules" in the header comment): counted, no HD error -- the vendor documents the call
 * as unsafe, not as an error.  `what` is the parameter (HD_STANDIN_QUERY_CHECK_CALIBRATION for
 * hdCheckCalibration). */
static void note_query_locked(HDenum what)
{
    if (!dev.sched_running)
        return;
    if (dev.servo_tid_set && pthread_equal(pthread_self(), dev.servo_tid))
        return;
    if (dev.app_queries++ == 0)
        dev.app_first_query = what;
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
    EnvConfig env;
    if (!parse_env_config(&env)) {
        fprintf(stderr, "hd_standin: %s\n", spec_error);
        push_error(HD_INVALID_VALUE, -2, HD_INVALID_HANDLE);
        pthread_mutex_unlock(&dev_mu);
        return HD_INVALID_HANDLE;
    }
    if (env.init_err_set) {                  /* HD_STANDIN_INIT_ERROR: a failing bring-up */
        push_error(env.init_err, env.init_internal, HD_INVALID_HANDLE);
        pthread_mutex_unlock(&dev_mu);
        return HD_INVALID_HANDLE;
    }
    if (env.wd_set) {
        dev.wd_budget = env.wd_budget;
        dev.wd_recover = env.wd_recover;
    }
    if (env.cal_set)
        dev.cal_state = env.cal;
    if (env.th_set) {
        dev.th_peak = env.th_peak;
        dev.th_cool = env.th_cool;
        dev.th_clear = env.th_clear;
    }
    if (env.rate_set)
        rate_jitter_set(env.rate_min, env.rate_max, env.rate_seed);
    const char *rp = getenv("HD_STANDIN_REPORT");
    snprintf(dev.report_path, sizeof dev.report_path, "%s", rp ? rp : "");
    const char *tp = getenv("HD_STANDIN_TRACE");
    snprintf(dev.trace_path, sizeof dev.trace_path, "%s", tp ? tp : "");
    free(dev.trace);
    dev.trace = NULL;
    dev.trace_cap = dev.trace_n = 0;
    dev.trace_dropped = 0;
    if (dev.trace_path[0]) {
        dev.trace = malloc(sizeof(TraceRow) * TRACE_CAP_ROWS);   /* pages committed as used */
        if (dev.trace)
            dev.trace_cap = TRACE_CAP_ROWS;
        else
            fprintf(stderr, "hd_standin: HD_STANDIN_TRACE=%s: out of memory, no trace\n",
                    dev.trace_path);
    }
    memset(&dev.st, 0, sizeof dev.st);
    dev.st.event_frame = -1;
    dev.nf_mask = 0;
    dev.initialized = 1;
    dev.current = 1;
    dev.force_enabled = 0;
    dev.fault = 0;
    dev.frame_depth = 0;
    dev.one_frame_limit = 1;
    dev.done_valid = 0;
    dev.app_queries = 0;
    dev.app_first_query = 0;
    dev.wd_tripped = 0;
    dev.wd_ok_since = -1.0;
    dev.wd_last_feed = now_s();
    dev.vel_limit = VEL_LIMIT_MM_S;
    dev.impulse_limit = IMPULSE_LIMIT_N_MS;
    dev.vel_check = dev.impulse_check = 1;
    for (int j = 0; j < 3; j++)
        dev.prev_req_force[j] = dev.prev_req_torque_mNm[j] = 0.0;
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
    TraceRow *rows = NULL;
    size_t n_rows = 0;
    char trace_path[4096] = "";
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h)) {
        if (dev.report_path[0] && !write_report_locked(dev.report_path, "hdDisableDevice"))
            fprintf(stderr, "hd_standin: cannot write HD_STANDIN_REPORT=%s\n", dev.report_path);
        if (dev.trace) {                     /* detach: written below without the lock */
            rows = dev.trace;
            n_rows = dev.trace_n;
            snprintf(trace_path, sizeof trace_path, "%s", dev.trace_path);
            dev.trace = NULL;
            dev.trace_cap = 0;
        }
        dev.initialized = 0;
        dev.current = 0;
        dev.force_enabled = 0;
        dev.fault = 0;
        dev.frame_depth = 0;
        dev.wd_tripped = 0;
        zero_command_locked();
    }
    pthread_mutex_unlock(&dev_mu);
    if (rows) {
        if (!write_trace(trace_path, rows, n_rows))
            fprintf(stderr, "hd_standin: cannot write HD_STANDIN_TRACE=%s\n", trace_path);
        free(rows);
    }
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
        dev.current = 1;                     /* "automatically makes the supplied device current" */
        /* One frame per device per scheduler tick (OpenHaptics_Ref.pdf, hdBeginFrame): "Only one
         * frame is allowed per device per scheduler tick unless HD_ONE_FRAME_LIMIT is disabled.
         * However, frames for the same device can be nested within a scheduler tick."  Errors:
         * "HD_ILLEGAL_BEGIN if a frame was already completed for the current device within the
         * current scheduler tick."  Only an outermost begin is checked (a nested one is
         * allowed), and only while the scheduler runs: without it there is no scheduler tick
         * (see "Frames" in the header comment).  The rejected begin opens no frame and takes no
         * snapshot: a set before the matching hdEndFrame is HD_FRAME_ERROR and that hdEndFrame
         * is HD_ILLEGAL_END ("called without a matching hdBeginFrame()", Ref Table A-15). */
        if (dev.frame_depth == 0 && dev.one_frame_limit && dev.sched_running && dev.done_valid &&
            dev.done_tick == dev.tick_id) {
            push_error(HD_ILLEGAL_BEGIN, 0, h);
            pthread_mutex_unlock(&dev_mu);
            return;
        }
        if (dev.frame_depth++ == 0) {
            if (!dev.sched_running)
                __atomic_store_n(&ts_ref_ns, now_ns(), __ATOMIC_RELEASE);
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

/* |v| of 3 */
static double norm3(const double *v)
{
    return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
}

/* the frame's request (`force`: the Cartesian force it sends, zero when the joint torque
 * overrides it) changes from the previous frame's by more than the impulse limit:
 * max(|dF|, |dtau| / TORQUE_ARM) per nominal servo period, N/ms */
static int impulse_exceeded_locked(const double *force)
{
    double df[3], dt[3];
    for (int j = 0; j < 3; j++) {
        df[j] = force[j] - dev.prev_req_force[j];
        dt[j] = 1e-3 * (dev.pend_torque_mNm[j] - dev.prev_req_torque_mNm[j]) / TORQUE_ARM;
    }
    unsigned long hz = __atomic_load_n(&rate_hz, __ATOMIC_RELAXED);
    double period_ms = 1000.0 / (double)(hz ? hz : 1000);
    double imp = fmax(norm3(df), norm3(dt)) / period_ms;
    return imp > dev.impulse_limit * (1.0 + FORCE_TOL);
}

/* the device's tip moves faster than the velocity limit now (|HD_CURRENT_VELOCITY|, mm/s) */
static int velocity_exceeded_locked(void)
{
    double J[3][3], qb[3], v[3];
    believed_q_locked(dev.q, qb);
    jacobian(qb, J);
    for (int i = 0; i < 3; i++)
        v[i] = 1e3 * (J[i][0] * dev.qd[0] + J[i][1] * dev.qd[1] + J[i][2] * dev.qd[2]);
    return norm3(v) > dev.vel_limit * (1.0 + FORCE_TOL);
}

void hdEndFrame(HHD h)
{
    pthread_mutex_lock(&dev_mu);
    if (check_handle_locked(h)) {
        if (dev.frame_depth <= 0) {
            push_error(HD_ILLEGAL_END, 0, h);
        } else if (--dev.frame_depth == 0) {
            double t_commit = now_s();
            dev.done_tick = dev.tick_id;     /* a frame completed in this tick (HD_ILLEGAL_BEGIN) */
            dev.done_valid = dev.sched_running;
            wd_check_locked(t_commit, 1);    /* a commit updates the device */
            account_frame_locked();
            /* Joint torque overrides force (OpenHaptics_ProgGuide.pdf, "Force/Torque Control"):
             * "setting the value of HD_CURRENT_JOINT_TORQUE will override the HD_CURRENT_FORCE
             * value".  The text gives no order, so a frame that set the joint torque (any value,
             * before or after the force) sends no Cartesian force: the force is neither output
             * nor checked against the limits.  hdGetDoublev(HD_CURRENT_FORCE) in the frame still
             * returns what was set ("will return whatever value the user set"). */
            double eff_force[3];
            for (int j = 0; j < 3; j++)
                eff_force[j] = dev.pend_torque_set ? 0.0 : dev.pend_force[j];
            if (dev.fault) {
                zero_command_locked();
                push_error(dev.fault, -(int)dev.fault, h);
            } else {
                double fn = norm3(eff_force);
                double tmax_mNm = 1e3 * dev.max_force * TORQUE_ARM;
                int over = fn > dev.max_force * (1.0 + FORCE_TOL);
                for (int j = 0; j < 3; j++)
                    over |= fabs(dev.pend_torque_mNm[j]) > tmax_mNm * (1.0 + FORCE_TOL);
                if (over) {
                    zero_command_locked();
                    push_error(HD_EXCEEDED_MAX_FORCE, 0, h);
                } else if (dev.impulse_check && impulse_exceeded_locked(eff_force)) {
                    zero_command_locked();
                    dev.st.impulse_errors++;
                    push_error(HD_EXCEEDED_MAX_FORCE_IMPULSE, 0, h);
                } else if (dev.vel_check && dev.force_enabled && velocity_exceeded_locked()) {
                    zero_command_locked();
                    dev.st.velocity_errors++;
                    push_error(HD_EXCEEDED_MAX_VELOCITY, 0, h);
                } else {
                    memcpy(dev.force, eff_force, sizeof dev.force);
                    memcpy(dev.torque_mNm, dev.pend_torque_mNm, sizeof dev.torque_mNm);
                }
                if (dev.warm) {              /* every frame while warm, output on or off */
                    dev.st.warm_frames++;
                    push_error(HD_WARM_MOTORS, 0, h);
                }
            }
            memcpy(dev.prev_req_force, eff_force, sizeof dev.prev_req_force);
            memcpy(dev.prev_req_torque_mNm, dev.pend_torque_mNm, sizeof dev.prev_req_torque_mNm);
            commit_motor_torque_locked();
            memcpy(dev.last_force, dev.force, sizeof dev.force);
            memcpy(dev.last_torque_mNm, dev.torque_mNm, sizeof dev.torque_mNm);
            dev.frames++;
            trace_record_locked(t_commit);
        }
    }
    pthread_mutex_unlock(&dev_mu);
}

static int known_cap(HDenum cap)
{
    return (cap >= HD_FORCE_OUTPUT && cap <= HD_ONE_FRAME_LIMIT) ||
           cap == HD_SOFTWARE_VELOCITY_LIMIT || cap == HD_SOFTWARE_FORCE_IMPULSE_LIMIT;
}

static void set_cap_locked(HDenum cap, int on)
{
    if (cap == HD_FORCE_OUTPUT) {
        if (on && !dev.force_enabled)
            dev.wd_last_feed = now_s();      /* the watchdog counts from the arming */
        dev.force_enabled = on;
    } else if (cap == HD_SOFTWARE_VELOCITY_LIMIT) {
        dev.vel_check = on;
    } else if (cap == HD_SOFTWARE_FORCE_IMPULSE_LIMIT) {
        dev.impulse_check = on;
    } else if (cap == HD_ONE_FRAME_LIMIT) {
        dev.one_frame_limit = on;
    }
}

void hdEnable(HDenum cap)
{
    pthread_mutex_lock(&dev_mu);
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    else if (!known_cap(cap))
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    else
        set_cap_locked(cap, 1);
    pthread_mutex_unlock(&dev_mu);
}

void hdDisable(HDenum cap)
{
    pthread_mutex_lock(&dev_mu);
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    else if (!known_cap(cap))
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    else
        set_cap_locked(cap, 0);
    pthread_mutex_unlock(&dev_mu);
}

HDboolean hdIsEnabled(HDenum cap)
{
    pthread_mutex_lock(&dev_mu);
    int on = 0;
    if (dev.initialized) {
        if (cap == HD_FORCE_OUTPUT)
            on = dev.force_enabled;
        else if (cap == HD_SOFTWARE_VELOCITY_LIMIT)
            on = dev.vel_check;
        else if (cap == HD_SOFTWARE_FORCE_IMPULSE_LIMIT)
            on = dev.impulse_check;
        else if (cap == HD_ONE_FRAME_LIMIT)
            on = dev.one_frame_limit;
    }
    pthread_mutex_unlock(&dev_mu);
    return (HDboolean)on;
}

/* servo rate now, Hz: measured (instantaneous: 1/T of the last tick; average: over the last
 * complete 1 s window, or since the start until one is complete), nominal before any tick */
static double rate_locked(int instantaneous)
{
    double nominal = (double)__atomic_load_n(&rate_hz, __ATOMIC_RELAXED);
    if (instantaneous)
        return dev.inst_rate > 0.0 ? dev.inst_rate : nominal;
    if (dev.avg_rate > 0.0)
        return dev.avg_rate;
    if (dev.win_ticks >= 10 && dev.tick_t_last > dev.win_t0)
        return (double)dev.win_ticks / (dev.tick_t_last - dev.win_t0);
    return nominal;
}

/* parameters with an integer (or boolean) value, not readable with hdGetDoublev */
static int integer_param(HDenum p)
{
    return p == HD_CURRENT_BUTTONS || p == HD_CURRENT_INKWELL_SWITCH || p == HD_INPUT_DOF ||
           p == HD_OUTPUT_DOF || p == HD_CALIBRATION_STYLE;
}

/* parameters hdGetDoublev answers */
static int double_param(HDenum p)
{
    switch (p) {
    case HD_CURRENT_JOINT_ANGLES: case HD_CURRENT_GIMBAL_ANGLES: case HD_CURRENT_POSITION:
    case HD_CURRENT_VELOCITY: case HD_NOMINAL_MAX_FORCE: case HD_NOMINAL_MAX_CONTINUOUS_FORCE:
    case HD_CURRENT_FORCE: case HD_CURRENT_JOINT_TORQUE: case HD_MOTOR_TEMPERATURE:
    case HD_SOFTWARE_VELOCITY_LIMIT: case HD_SOFTWARE_FORCE_IMPULSE_LIMIT: case HD_UPDATE_RATE:
    case HD_INSTANTANEOUS_UPDATE_RATE:
        return 1;
    default:
        return 0;
    }
}

/* hdGetDoublev's answer; 1, or 0 with the error pushed */
static int get_doublev_locked(HDenum pname, HDdouble *p)
{
    if (!dev.initialized) {
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
        return 0;
    }
    /* inside a frame: the frame's snapshot; outside: the live state; as the device believes
     * it (calibration error), then an injected non-finite reading */
    double q[3], qd[3];
    believed_q_locked(dev.frame_depth > 0 ? dev.frame_q : dev.q, q);
    memcpy(qd, dev.frame_depth > 0 ? dev.frame_qd : dev.qd, sizeof qd);
    if (dev.nf_mask) {
        for (int j = 0; j < 3; j++) {
            if ((dev.nf_mask >> j) & 1) {
                q[j] = dev.nf_value[j];
                qd[j] = dev.nf_value[j];
            }
        }
    }
    switch (pname) {
    case HD_CURRENT_JOINT_ANGLES:
        p[0] = q[0]; p[1] = q[1]; p[2] = q[2];
        break;
    case HD_CURRENT_GIMBAL_ANGLES:
        memcpy(p, dev.gimbal, 3 * sizeof(double));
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
    /* outside a frame: "HD_CURRENT_FORCE will return the force that was set in the previous
     * frame" (OpenHaptics_ProgGuide.pdf, "State"), i.e. the request, not what the stand-in
     * committed after zeroing or the joint torque override */
    case HD_CURRENT_FORCE:
        memcpy(p, dev.frame_depth > 0 ? dev.pend_force : dev.st.last_req_force, 3 * sizeof(double));
        break;
    case HD_CURRENT_JOINT_TORQUE:
        memcpy(p, dev.frame_depth > 0 ? dev.pend_torque_mNm : dev.st.last_req_torque_mNm,
               3 * sizeof(double));
        break;
    case HD_MOTOR_TEMPERATURE:
        for (int j = 0; j < 3; j++)
            p[j] = fmin(fmax(dev.temp[j], 0.0), 1.0);
        break;
    case HD_SOFTWARE_VELOCITY_LIMIT:
        p[0] = dev.vel_limit;
        break;
    case HD_SOFTWARE_FORCE_IMPULSE_LIMIT:
        p[0] = dev.impulse_limit;
        break;
    case HD_UPDATE_RATE:
        p[0] = rate_locked(0);
        break;
    case HD_INSTANTANEOUS_UPDATE_RATE:
        p[0] = rate_locked(1);
        break;
    default:
        push_error(integer_param(pname) ? HD_INVALID_INPUT_TYPE : HD_INVALID_ENUM, 0, DEV_HANDLE);
        return 0;
    }
    return 1;
}

/* values hdGetDoublev writes for a parameter (1 or 3) */
static int double_param_count(HDenum p)
{
    switch (p) {
    case HD_CURRENT_JOINT_ANGLES: case HD_CURRENT_GIMBAL_ANGLES: case HD_CURRENT_POSITION:
    case HD_CURRENT_VELOCITY: case HD_CURRENT_FORCE: case HD_CURRENT_JOINT_TORQUE:
    case HD_MOTOR_TEMPERATURE:
        return 3;
    default:
        return 1;
    }
}

void hdGetDoublev(HDenum pname, HDdouble *p)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    note_query_locked(pname);
    get_doublev_locked(pname, p);
    pthread_mutex_unlock(&dev_mu);
}

/* the same parameters as hdGetDoublev, as floats (OpenHaptics_Ref.pdf, hdGet: "void
 * hdGetFloatv(HDenum pname, HDfloat *params)"; the vendor's examples read e.g.
 * HD_NOMINAL_MAX_FORCE this way) */
void hdGetFloatv(HDenum pname, HDfloat *p)
{
    HDdouble d[3];
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    note_query_locked(pname);
    if (get_doublev_locked(pname, d)) {
        for (int i = 0; i < double_param_count(pname); i++)
            p[i] = (HDfloat)d[i];
    }
    pthread_mutex_unlock(&dev_mu);
}

void hdGetIntegerv(HDenum pname, HDint *p)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    note_query_locked(pname);
    if (!dev.initialized) {
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
        pthread_mutex_unlock(&dev_mu);
        return;
    }
    switch (pname) {
    case HD_CURRENT_BUTTONS:
        p[0] = 0;                            /* no buttons are modelled */
        break;
    case HD_CURRENT_INKWELL_SWITCH:
        p[0] = dev.inkwell ? 1 : 0;
        break;
    case HD_INPUT_DOF:
        p[0] = 6;                            /* position + gimbal sensed */
        break;
    case HD_OUTPUT_DOF:
        p[0] = 3;                            /* three motors */
        break;
    case HD_CALIBRATION_STYLE:
        p[0] = CAL_STYLES;
        break;
    case HD_UPDATE_RATE:
        p[0] = (HDint)lround(rate_locked(0));
        break;
    case HD_INSTANTANEOUS_UPDATE_RATE:
        p[0] = (HDint)lround(rate_locked(1));
        break;
    default:
        push_error(double_param(pname) ? HD_INVALID_INPUT_TYPE : HD_INVALID_ENUM, 0, DEV_HANDLE);
    }
    pthread_mutex_unlock(&dev_mu);
}

void hdGetBooleanv(HDenum pname, HDboolean *p)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    note_query_locked(pname);
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    else if (pname == HD_CURRENT_INKWELL_SWITCH)
        p[0] = (HDboolean)(dev.inkwell ? 1 : 0);
    else
        push_error(double_param(pname) || integer_param(pname) ? HD_INVALID_INPUT_TYPE
                                                               : HD_INVALID_ENUM, 0, DEV_HANDLE);
    pthread_mutex_unlock(&dev_mu);
}

HDstring hdGetString(HDenum pname)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    note_query_locked(pname);
    const char *r = "";
    if (!dev.initialized) {
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    } else {
        switch (pname) {
        case HD_DEVICE_MODEL_TYPE: r = MODEL_TYPE; break;
        case HD_DEVICE_SERIAL_NUMBER: r = SERIAL_NUMBER; break;
        case HD_DEVICE_VENDOR: r = VENDOR; break;
        case HD_VERSION: r = HD_VERSION_STR; break;
        case HD_DEVICE_DRIVER_VERSION: r = DRIVER_VERSION; break;
        default:
            push_error(double_param(pname) || integer_param(pname) ? HD_INVALID_INPUT_TYPE
                                                                   : HD_INVALID_ENUM, 0, DEV_HANDLE);
        }
    }
    pthread_mutex_unlock(&dev_mu);
    return r;
}

void hdSetDoublev(HDenum pname, const HDdouble *p)
{
    pthread_mutex_lock(&dev_mu);
    if (!dev.initialized) {
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    } else if (pname == HD_SOFTWARE_VELOCITY_LIMIT || pname == HD_SOFTWARE_FORCE_IMPULSE_LIMIT) {
        if (!(isfinite(p[0]) && p[0] > 0.0))
            push_error(HD_INVALID_VALUE, 0, DEV_HANDLE);
        else if (pname == HD_SOFTWARE_VELOCITY_LIMIT)
            dev.vel_limit = p[0];
        else
            dev.impulse_limit = p[0];
    } else if (pname != HD_CURRENT_FORCE && pname != HD_CURRENT_JOINT_TORQUE) {
        push_error(HD_INVALID_ENUM, 0, DEV_HANDLE);
    } else if (dev.frame_depth <= 0) {
        /* the force outputs are restricted to a frame: "Setting state for a device, outside a
         * frame for that device" is a frame error (OpenHaptics_ProgGuide.pdf, "Frames");
         * HD_FRAME_ERROR: "A function that is restricted to being called within a frame was
         * called outside of one" (OpenHaptics_Ref.pdf, Table A-15) */
        push_error(HD_FRAME_ERROR, 0, DEV_HANDLE);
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

/* ------------------------------------------------------------ calibration */
/* Not restricted to a frame: the vendor's Calibration.c calls it outside one
 * (UpdateCalibrationCallback), but always through the scheduler once it runs, so it counts as a
 * state query (note_query_locked). */
HDenum hdCheckCalibration(void)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    note_query_locked(HD_STANDIN_QUERY_CHECK_CALIBRATION);
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    HDenum c = dev.cal_state;
    pthread_mutex_unlock(&dev_mu);
    return c;
}

/* not restricted to a frame either (Calibration.c, UpdateCalibrationCallback) */
void hdUpdateCalibration(HDenum style)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (!dev.initialized)
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
    else if (style == 0 || (style & ~(HDenum)CAL_STYLES))
        push_error(HD_DEVICE_FAULT, -(int)style, DEV_HANDLE);   /* "could not be performed" */
    else if (dev.cal_state == HD_CALIBRATION_NEEDS_UPDATE)
        dev.cal_state = HD_CALIBRATION_OK;   /* the data found in the inkwell is flushed */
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
    int64_t t_ns = now_ns();
    __atomic_store_n(&ts_ref_ns, t_ns, __ATOMIC_RELEASE);
    double t = 1e-9 * (double)t_ns;
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    /* measured rate: 1/T since the last tick, and ticks per second over 1 s windows */
    if (dev.tick_t_last > 0.0 && t > dev.tick_t_last)
        dev.inst_rate = 1.0 / (t - dev.tick_t_last);
    dev.tick_t_last = t;
    if (dev.win_t0 < 0.0) {
        dev.win_t0 = t;
        dev.win_ticks = 0;
    } else {
        dev.win_ticks++;
        if (t - dev.win_t0 >= 1.0) {
            dev.avg_rate = (double)dev.win_ticks / (t - dev.win_t0);
            dev.win_t0 = t;
            dev.win_ticks = 0;
        }
    }
    dev.tick_id++;                           /* a new scheduler tick: a new frame is allowed */
    apply_injections_locked();
    integrate_locked(t);
    wd_check_locked(t, 0);                   /* a stall between ticks */
    /* inkwell calibration: the servo loop finds calibration data while the stylus is in it */
    if (dev.initialized && dev.inkwell && dev.cal_state == HD_CALIBRATION_NEEDS_MANUAL_INPUT)
        dev.cal_state = HD_CALIBRATION_NEEDS_UPDATE;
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

    /* the end of the tick updates the device (a callback that blocked the thread is caught here) */
    pthread_mutex_lock(&dev_mu);
    wd_check_locked(now_s(), 1);
    pthread_mutex_unlock(&dev_mu);
}

static void ts_add_ns(struct timespec *t, long ns)
{
    t->tv_nsec += ns;
    while (t->tv_nsec >= 1000000000L) {
        t->tv_nsec -= 1000000000L;
        t->tv_sec++;
    }
}

/* The servo thread's priority.  OpenHaptics_ProgGuide.pdf (danepowell/openhaptics
 * usr/share/3DTouch/doc), "The Scheduler": "The scheduler manages a high frequency, high priority
 * thread for sending forces and retrieving state information from the device"; "the haptics
 * rendering loop must maintain a 1000 Hz refresh rate and thus should never wait on another lower
 * priority thread".  So the stand-in's scheduler thread asks for SCHED_FIFO at priority
 * HD_STANDIN_SCHED_PRIORITY (default 80, an ASSUMPTION: the vendor's number is not public; above
 * typical application real-time threads), read at hdStartScheduler; "0" or a refusal by the OS
 * (no privilege) leaves it at normal priority, quietly, as the real library must run either way. */
static int sched_fifo_priority = 0;   /* what the servo thread got: 0 = normal priority */

static void servo_thread_priority(void)
{
    const char *v = getenv("HD_STANDIN_SCHED_PRIORITY");
    int want = 80;
    if (v && *v) {
        char *end = NULL;
        long x = strtol(v, &end, 10);
        want = (end && *end == '\0' && x >= 0 && x <= 99) ? (int)x : 80;
    }
    sched_fifo_priority = 0;
    if (want <= 0)
        return;
    int lo = sched_get_priority_min(SCHED_FIFO), hi = sched_get_priority_max(SCHED_FIFO);
    struct sched_param sp;
    sp.sched_priority = want < lo ? lo : want > hi ? hi : want;
    if (pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0)
        sched_fifo_priority = sp.sched_priority;
}

int hdStandinSchedulerPriority(void)
{
    return __atomic_load_n(&sched_fifo_priority, __ATOMIC_RELAXED);
}

static void *scheduler_main(void *arg)
{
    (void)arg;
    pthread_mutex_lock(&dev_mu);
    dev.servo_tid = pthread_self();          /* queries from here are the servo loop's */
    dev.servo_tid_set = 1;
    pthread_mutex_unlock(&dev_mu);
    servo_thread_priority();
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    for (;;) {
        if (__atomic_load_n(&sch_stop, __ATOMIC_ACQUIRE))
            break;
        run_tick();
        long period_ns = next_period_ns(__atomic_load_n(&rate_hz, __ATOMIC_RELAXED));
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
    __atomic_store_n(&rate_hz, (unsigned long)hz, __ATOMIC_RELAXED);
    pthread_mutex_unlock(&sch_mu);
}

void hdStartScheduler(void)
{
    pthread_mutex_lock(&sch_mu);
    if (sch_running) {
        /* "There is only one scheduler, so it needs to be started once" (OpenHaptics_Ref.pdf,
         * hdStartScheduler; OpenHaptics_ProgGuide.pdf, "Haptic Device Operations": "there is only
         * one scheduler so it just needs to be started once").  The Ref names no error for a
         * second start; HD_INVALID_OPERATION ("The operation could not be performed", Table
         * A-15) is an ASSUMPTION.  The running scheduler is not disturbed. */
        pthread_mutex_unlock(&sch_mu);
        push_error(HD_INVALID_OPERATION, 0, HD_INVALID_HANDLE);
        return;
    }
    __atomic_store_n(&sch_stop, 0, __ATOMIC_RELEASE);
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    dev.t_phys = -1.0;                       /* the plant starts now */
    dev.sched_running = 1;
    dev.done_valid = 0;                      /* no frame completed in this run's ticks yet */
    dev.servo_tid_set = 0;
    dev.wd_last_feed = now_s();              /* the watchdog counts from now */
    dev.wd_tripped = 0;
    dev.wd_ok_since = -1.0;
    dev.tick_t_last = dev.inst_rate = dev.avg_rate = dev.win_t0 = -1.0;
    dev.win_ticks = 0;
    pthread_mutex_unlock(&dev_mu);
    int rc = pthread_create(&sch_thread, NULL, scheduler_main, NULL);
    if (rc != 0) {
        pthread_mutex_lock(&dev_mu);
        dev.sched_running = 0;
        pthread_mutex_unlock(&dev_mu);
        pthread_mutex_unlock(&sch_mu);
        push_error(HD_TIMER_ERROR, rc, HD_INVALID_HANDLE);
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
    pthread_mutex_lock(&dev_mu);
    dev.sched_running = 0;                   /* no servo loop: the watchdog is not armed */
    dev.servo_tid_set = 0;
    dev.done_valid = 0;
    dev.wd_tripped = 0;
    dev.wd_ok_since = -1.0;
    pthread_mutex_unlock(&dev_mu);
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

HDboolean hdWaitForCompletion(HDSchedulerHandle h, HDWaitCode param)
{
    if (param != HD_WAIT_CHECK_STATUS && param != HD_WAIT_INFINITE) {
        push_error(HD_INVALID_VALUE, 0, HD_INVALID_HANDLE);
        return 0;
    }
    pthread_mutex_lock(&sch_mu);
    int scheduled = 0;
    for (int i = 0; i < MAX_CB; i++)
        scheduled |= entries[i].active && !entries[i].done && entries[i].handle == h && h != 0;
    if (param == HD_WAIT_CHECK_STATUS) {
        pthread_mutex_unlock(&sch_mu);
        return (HDboolean)scheduled;
    }
    while (scheduled) {
        if (!sch_running || in_scheduler_thread()) {  /* it could never complete: no wait */
            pthread_mutex_unlock(&sch_mu);
            return 0;
        }
        pthread_cond_wait(&sch_cv, &sch_mu);
        scheduled = 0;
        for (int i = 0; i < MAX_CB; i++)
            scheduled |= entries[i].active && !entries[i].done && entries[i].handle == h;
    }
    pthread_mutex_unlock(&sch_mu);
    return 1;
}

HDdouble hdGetSchedulerTimeStamp(void)
{
    int64_t ref = __atomic_load_n(&ts_ref_ns, __ATOMIC_ACQUIRE);
    if (ref == 0)
        return 0.0;
    return 1e-9 * (double)(now_ns() - ref);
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

unsigned long long hdStandinAppThreadQueries(void)
{
    pthread_mutex_lock(&dev_mu);
    unsigned long long n = dev.app_queries;
    pthread_mutex_unlock(&dev_mu);
    return n;
}

unsigned int hdStandinFirstAppThreadQuery(void)
{
    pthread_mutex_lock(&dev_mu);
    unsigned int w = dev.app_first_query;
    pthread_mutex_unlock(&dev_mu);
    return w;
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
    rate_jitter_set(0.0, 0.0, 0);
    pthread_mutex_lock(&err_mu);
    err_top = 0;
    pthread_mutex_unlock(&err_mu);
    return 1;
}

/* ------------------------------------------ controls of the modelled device behaviours */
int hdStandinSetWatchdog(double budget_s, double recover_s)
{
    if (!(budget_s >= 0.0 && budget_s <= 10.0 && recover_s >= 0.0 && recover_s <= 60.0))
        return 0;
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    dev.wd_budget = budget_s;
    dev.wd_recover = recover_s;
    pthread_mutex_unlock(&dev_mu);
    return 1;
}

void hdStandinGetWatchdog(double *budget_s, double *recover_s)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (budget_s)
        *budget_s = dev.wd_budget;
    if (recover_s)
        *recover_s = dev.wd_recover;
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinGetWatchdogState(unsigned long long *trips, int *tripped)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    if (trips)
        *trips = dev.st.watchdog_trips;
    if (tripped)
        *tripped = dev.wd_tripped;
    pthread_mutex_unlock(&dev_mu);
}

int hdStandinSetCalibration(HDenum state)
{
    if (state != HD_CALIBRATION_OK && state != HD_CALIBRATION_NEEDS_UPDATE &&
        state != HD_CALIBRATION_NEEDS_MANUAL_INPUT)
        return 0;
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    dev.cal_state = state;
    pthread_mutex_unlock(&dev_mu);
    return 1;
}

void hdStandinGetCalibrationOffset(double *off3)
{
    memcpy(off3, CAL_OFFSET, sizeof CAL_OFFSET);
}

void hdStandinSetInkwell(int in_inkwell)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    dev.inkwell = in_inkwell ? 1 : 0;
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinSetGimbal(const double *angles3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    for (int j = 0; j < 3; j++)
        dev.gimbal[j] = angles3 ? angles3[j] : 0.0;
    pthread_mutex_unlock(&dev_mu);
}

void hdStandinSetJointVelocity(const double *qd3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    memcpy(dev.qd, qd3, sizeof dev.qd);
    memcpy(dev.frame_qd, dev.qd, sizeof dev.qd);
    pthread_mutex_unlock(&dev_mu);
}

int hdStandinSetThermal(double t_peak_s, double tau_cool_s, double clear)
{
    if (!(t_peak_s > 0.0 && isfinite(t_peak_s) && tau_cool_s > 0.0 && isfinite(tau_cool_s) &&
          clear > 0.0 && clear < 1.0))
        return 0;
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    dev.th_peak = t_peak_s;
    dev.th_cool = tau_cool_s;
    dev.th_clear = clear;
    warm_update_locked();
    pthread_mutex_unlock(&dev_mu);
    return 1;
}

void hdStandinSetMotorTemperature(const double *temp3)
{
    pthread_mutex_lock(&dev_mu);
    ensure_defaults_locked();
    for (int j = 0; j < 3; j++)
        dev.temp[j] = isfinite(temp3[j]) && temp3[j] > 0.0 ? temp3[j] : 0.0;
    warm_update_locked();
    pthread_mutex_unlock(&dev_mu);
}

int hdStandinSetRateJitter(double min_hz, double max_hz, unsigned long long seed)
{
    if (!rate_jitter_valid(min_hz, max_hz))
        return 0;
    rate_jitter_set(min_hz, max_hz, seed);
    return 1;
}
