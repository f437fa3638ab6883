/**
 * @file car_fw.h
 *
 * @brief The car's firmware core in C99: a port of firmware_proto/firmware.py, rx_check.py and e2e.py.
 *
 * State machine (BOOT, DISARMED, ARMED, FAILSAFE, ESTOP), arming rules with the session token, watchdogs of
 * BRAKE_CMD / DRIVE_CMD / RIG_HEARTBEAT, E-stop, the E2E receive checks (per-frame check status feeding the
 * supervision state machine NODATA / INIT / VALID / INVALID over a window), the error-budget fail-safe and
 * the long-horizon error score of BRAKE_CMD (a leaky bucket),
 * the per-wheel brake PWM demand, and the frames the car sends (CAR_STATUS, CAR_DIAG, FW_IDENT, the sensor frames).
 * The Python reference is the specification; tests/test_c_firmware.py drives both side by side and
 * compares states, demands and every sent frame bit for bit.
 *
 * No heap, no OS, fixed-size state (sizeof(car_fw_t), 1136 bytes on Cortex-M4), no floating point: every value is an
 * integer in its DBC signal's raw units, every time an unsigned 64-bit count of HAL time units
 * (microseconds on a board). The generated car.c's encode/decode helpers (double) are not called; a
 * board build with -ffunction-sections -Wl,--gc-sections drops them (the ARM build checks no soft-float
 * routine is linked). The core reaches hardware only through car_hal.h.
 *
 *     car_fw_t fw;                       // static storage
 *     car_fw_init(&fw, &config, car_hal_time_us(NULL), NULL);
 *     for (;;) { wait_for_tick(); car_fw_step(&fw); }   // at the tick rate, e.g. 1 kHz
 *
 * The finer calls (car_fw_receive, car_fw_update, car_fw_frame) take the time explicitly; the host build
 * and the emulated car use them.
 */

#ifndef CAR_FW_H
#define CAR_FW_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "car.h"
#include "car_e2e.h"
#include "car_hal.h"

#define CAR_FW_WINDOW_MAX CAR_E2E_WINDOW_MAX /* largest error_window (FirmwareConfig's bound) */
#define CAR_FW_DIAG_MAX (4095u)  /* CAR_DIAG's 12-bit counters saturate here */
#define CAR_FW_MAP_POINTS (8u)   /* the servo map's largest number of points (firmware.MAP_POINTS) */

/* Check statuses (CAR_E2E_OK .. CAR_E2E_ERROR) and supervision states (CAR_E2E_NODATA .. CAR_E2E_INVALID)
 * are car_e2e.h's: the one C receive machine of firmware_proto/e2e.py, which this core runs per frame. */

/** Why a received frame was not new valid data (firmware_proto.codec.Fault); 0 = new valid data. */
enum car_fw_fault {
    CAR_FW_FAULT_NONE = 0,
    CAR_FW_FAULT_UNKNOWN_ID,
    CAR_FW_FAULT_WRONG_LENGTH,
    CAR_FW_FAULT_BAD_CRC,
    CAR_FW_FAULT_OUT_OF_RANGE,
    CAR_FW_FAULT_COUNTER_REPEATED,
    CAR_FW_FAULT_COUNTER_JUMP,
    CAR_FW_FAULT_NOT_VALID,
    CAR_FW_FAULT_STALE_CHALLENGE /* intact, but BRAKE_CMD echoes neither the current nor the previous challenge */
};

/** Why the latest ARM was refused (Firmware.arm_refused); 0 = it was not. */
enum car_fw_arm_refused {
    CAR_FW_ARM_OK = 0,
    CAR_FW_ARM_REPEATED,       /* a repeated RIG_COMMAND */
    CAR_FW_ARM_TOKEN,          /* not the car's current session token */
    CAR_FW_ARM_STATE,          /* not DISARMED */
    CAR_FW_ARM_ESTOP,          /* the heartbeat requests E-stop */
    CAR_FW_ARM_INVALID,        /* a command frame is not valid */
    CAR_FW_ARM_LOCKED,         /* within arm_lockout of a wrong token: not even compared */
    CAR_FW_ARM_CLOCK           /* the latest clock window of car_fw_step was wrong */
};

/** Why the latest CLEAR was refused (Firmware.clear_refused); 0 = it was not. */
enum car_fw_clear_refused {
    CAR_FW_CLEAR_OK = 0,
    CAR_FW_CLEAR_REPEATED,
    CAR_FW_CLEAR_LOCKED,
    CAR_FW_CLEAR_TOKEN,
    CAR_FW_CLEAR_ESTOP,        /* the heartbeat requests E-stop */
    CAR_FW_CLEAR_WHEELS,       /* a wheel faster than CAR_FW_CLEAR_WHEEL_RAW, or no WHEEL_SPEED sent yet */
    CAR_FW_CLEAR_BRAKE,        /* the newest BRAKE_CMD demands a brake */
    CAR_FW_CLEAR_THROTTLE      /* the newest DRIVE_CMD demands throttle */
};

/** The received frames, in car.dbc order. */
enum car_fw_rx {
    CAR_FW_RX_RIG_COMMAND = 0,
    CAR_FW_RX_BRAKE_CMD,
    CAR_FW_RX_DRIVE_CMD,
    CAR_FW_RX_RIG_HEARTBEAT,
    CAR_FW_RX_COUNT
};

/** The sent frames, in car.dbc order. */
enum car_fw_tx {
    CAR_FW_TX_IMU_ACCEL = 0,
    CAR_FW_TX_IMU_GYRO,
    CAR_FW_TX_WHEEL_SPEED,
    CAR_FW_TX_STEER_MEAS,
    CAR_FW_TX_CAR_STATUS,
    CAR_FW_TX_CAR_DIAG,
    CAR_FW_TX_FW_IDENT,
    CAR_FW_TX_COUNT
};

/** Latched fail-safe causes (Firmware.latched). */
#define CAR_FW_CAUSE_BRAKE_TIMEOUT (1u)
#define CAR_FW_CAUSE_DRIVE_TIMEOUT (2u)
#define CAR_FW_CAUSE_HEARTBEAT_TIMEOUT (4u)
#define CAR_FW_CAUSE_BRAKE_INVALID (8u)
#define CAR_FW_CAUSE_BRAKE_SCORE (16u) /* the long-horizon error score of BRAKE_CMD */
#define CAR_FW_CAUSE_CLOCK (32u)       /* the clock did not advance with car_fw_step's ticks */

#define CAR_FW_CHALLENGE_VALUES (255u)   /* challenges are 1..255 (0: none heard yet) */
#define CAR_FW_CHALLENGE_HISTORY (64u)   /* a new challenge is never one of the previous 64 (e2e.Challenge) */
#define CAR_FW_CLOCK_WINDOW_TICKS (16u)  /* the clock must advance 1/2..2x tick_period per tick over this many */
#define CAR_FW_CLEAR_WHEEL_RAW (20)      /* CLEAR leaves E-stop only with every wheel at most 1 rad/s (raw 0.05) */

/** Settings (FirmwareConfig with times in HAL units, already divided by the rate scale). */
typedef struct {
    uint64_t brake_timeout;
    uint64_t drive_timeout;
    uint64_t heartbeat_timeout;
    uint64_t boot_time;
    uint64_t challenge_period;           /* a new freshness challenge this often (BRAKE_CMD echoes it) */
    uint64_t arm_lockout;                /* ARM and CLEAR ignored this long after a wrong token */
    uint64_t tick_period;                /* car_fw_step's nominal tick, for the clock check */
    uint64_t tx_period[CAR_FW_TX_COUNT]; /* car_fw_step's send schedule; 0 = never sent by car_fw_step */
    uint16_t low_battery_raw;            /* battery below this raw value (0.02 V) is low */
    uint8_t max_delta_counter;           /* 1..3 */
    uint8_t error_window;                /* 4..CAR_FW_WINDOW_MAX */
    uint8_t error_budget;                /* 0..(error_window - 1) / 2 */
    uint8_t error_leak_frames;           /* 17..96: an invalid BRAKE_CMD adds this to the score, a new one drains 1 */
    uint8_t error_leak_budget;           /* 2..16: a score above this x error_leak_frames while ARMED fails safe */
    uint8_t version[3];                  /* major 0..15, minor 0..63, patch 0..63 */
    uint32_t source_hash;                /* FW_IDENT's build identity (board Makefile: fw_ident.h); 0 = none */
    /* the steering servo's map (FirmwareConfig.servo_*): road-wheel angle (0.0001 rad, DRIVE_CMD's raw unit,
     * increasing by at least 10, within +-12000) -> normalised command (per mille, -1000..1000, not decreasing),
     * piecewise linear; the first and last angles are the lock */
    int16_t servo_angle_raw[CAR_FW_MAP_POINTS];
    int16_t servo_command[CAR_FW_MAP_POINTS];
    uint8_t servo_points;                /* 2..CAR_FW_MAP_POINTS */
    uint16_t servo_neutral_us;           /* 1000..2000: the servo's pulse at command 0 */
    uint16_t servo_travel_us;            /* 100..1000: the pulse's swing at full command (neutral +- travel in 500..2500) */
    uint16_t esc_neutral_us;             /* 1000..2000: the ESC's pulse at throttle 0 */
    uint16_t esc_travel_us;              /* 100..1000: at full throttle (neutral +- travel in 500..2500) */
} car_fw_config_t;

/** Counts of one received frame (RxCounts, the part the firmware reports). */
typedef struct {
    uint32_t accepted;
    uint32_t bad_crc;
    uint32_t wrong_length;
    uint32_t out_of_range;
    uint32_t counter_repeated;
    uint32_t counter_jump;
    uint32_t not_valid;
    uint32_t stale_challenge;
} car_fw_counts_t;

/** Reception state of one frame (rx_check._Track). */
typedef struct {
    car_e2e_sm_t sm;         /* unused for the event frame RIG_COMMAND */
    car_fw_counts_t counts;
    uint64_t timeout;      /* 0 for the event frame */
    uint64_t last_ok;      /* valid if has_ok: the latest new valid data's time (an echo of the previous
                            * challenge only: no later than challenge_at when it arrived) */
    uint64_t last_frame;   /* valid if has_frame */
    uint8_t reference;     /* counter reference, CAR_E2E_NO_REFERENCE = none yet */
    uint8_t last_status;   /* car_e2e_status_t */
    bool has_ok;
    bool has_frame;
    bool has_latest;
    bool cyclic;
} car_fw_track_t;

/** What the actuators must do (Firmware.Demand), in raw DBC units. */
typedef struct {
    uint16_t brake_duty[4]; /* fl, fr, rl, rr, 0..1000 */
    int16_t steer_raw;      /* 0.0001 rad */
    int16_t throttle_raw;   /* 0.001 */
    uint16_t servo_pulse_us; /* the steering servo's PWM pulse: steer_raw through the settings' servo map */
    uint16_t esc_pulse_us;   /* the ESC's PWM pulse: throttle_raw through its travel */
} car_fw_demand_t;

/** Sensor readings in raw DBC units (clamped to the DBC ranges when packed). */
typedef struct {
    int32_t accel[3];
    int32_t gyro[3];
    int32_t wheel_speed[4];
    int32_t steer;
    int32_t battery;
} car_fw_sensors_t;

/** The whole firmware state: allocate statically. */
typedef struct {
    car_fw_config_t config;
    car_e2e_sm_config_t supervision; /* FirmwareConfig.supervision(): this window and budget, strict INIT */
    car_fw_track_t rx[CAR_FW_RX_COUNT];
    uint32_t unknown_id;
    struct car_rig_command_t command;  /* latest new valid frames, raw */
    struct car_brake_cmd_t brake;
    struct car_drive_cmd_t drive;
    struct car_rig_heartbeat_t heartbeat;
    uint64_t start;
    uint64_t now;           /* car_fw_step's extended clock */
    uint32_t last_hal_us;
    uint32_t rejected_at_status;
    uint32_t send_errors;
    uint64_t tx_next[CAR_FW_TX_COUNT]; /* car_fw_step's next due time of each sent frame */
    uint8_t tx_counter[CAR_FW_TX_COUNT];
    uint8_t state;          /* CAR_CAR_STATUS_STATE_*_CHOICE */
    uint8_t latched;        /* CAR_FW_CAUSE_* */
    uint8_t arm_refused;    /* enum car_fw_arm_refused */
    uint8_t transitions;    /* state changes, modulo 256 */
    uint16_t token;
    uint16_t brake_score;   /* BRAKE_CMD's error score (leaky bucket), 0..(error_leak_budget + 1) x error_leak_frames */
    uint64_t challenge_next;   /* when the next challenge is drawn */
    uint64_t challenge_at;     /* when the current challenge was drawn (the previous one superseded) */
    uint64_t lockout_until;    /* ARM and CLEAR ignored before this */
    uint64_t clock_ref;        /* car_fw_step's time at the start of the clock window */
    uint8_t challenge;         /* the current challenge (IMU_ACCEL), 1..255 */
    uint8_t challenge_prev;    /* the one before it, still accepted */
    uint8_t challenge_count;   /* issued challenges in the history, 0..CAR_FW_CHALLENGE_HISTORY */
    uint8_t challenge_top;     /* the history's next slot */
    uint8_t challenge_ring[CAR_FW_CHALLENGE_HISTORY];
    uint8_t challenge_used[32]; /* bit v: challenge v is in the history */
    uint8_t clear_refused;     /* enum car_fw_clear_refused */
    uint8_t clock_ticks;
    bool clock_ok;
    bool clock_started;        /* car_fw_step has run once: clock_ref holds */
    bool has_wheel;
    uint16_t wheel_raw_max;    /* the largest |wheel speed| of the latest WHEEL_SPEED sent, raw */
    void *hal;
} car_fw_t;

/** 0 if the settings are within FirmwareConfig's bounds, else a negative number naming the first bad one:
 *  -1 timeouts, -2 max_delta_counter, -3 error_window, -4 error_budget, -5 version, -6 error_leak_frames,
 *  -7 error_leak_budget, -8 challenge_period, arm_lockout or tick_period zero, -9 the servo map, -10 a servo or ESC
 *  pulse (neutral, travel). */
int car_fw_config_check(const car_fw_config_t *config);

/** Start in BOOT at time `now` (boot_time later DISARMED); `hal` is passed to every car_hal_* call.
 *  Returns car_fw_config_check(config); the state is only usable when it is 0. */
int car_fw_init(car_fw_t *fw, const car_fw_config_t *config, uint64_t now, void *hal);

/** Check one received frame at `now` and act on it as its kind allows; returns its enum car_fw_fault. */
int car_fw_receive(car_fw_t *fw, const car_can_frame_t *frame, uint64_t now);

/** Boot timer, watchdogs and error budget at `now`; writes the actuator demand. */
void car_fw_update(car_fw_t *fw, uint64_t now, car_fw_demand_t *demand);

/** The next frame `tx` (enum car_fw_tx) at `now`: payload, counter and CRC. CAR_STATUS marks the
 *  rejected-frame count as reported. Sensor frames use `sensors` (NULL allowed for the others). */
void car_fw_frame(car_fw_t *fw, int tx, uint64_t now, const car_fw_sensors_t *sensors, car_can_frame_t *out);

/** One firmware tick on a board: read the clock, drain the CAN receive queue, update, drive the PWMs,
 *  send the frames whose period has come round. */
void car_fw_step(car_fw_t *fw);

/* Inspection (tests, the host build, a debugger). */
int car_fw_state(const car_fw_t *fw);
uint16_t car_fw_token(const car_fw_t *fw);
int car_fw_rx_state(const car_fw_t *fw, int rx);
bool car_fw_rx_valid(const car_fw_t *fw, int rx, uint64_t now);
bool car_fw_rx_timed_out(const car_fw_t *fw, int rx, uint64_t now);
uint32_t car_fw_rejected(const car_fw_t *fw);
void car_fw_counts(const car_fw_t *fw, int rx, car_fw_counts_t *out);
uint32_t car_fw_unknown(const car_fw_t *fw);
int car_fw_latched(const car_fw_t *fw);
int car_fw_arm_refused(const car_fw_t *fw);
uint16_t car_fw_brake_score(const car_fw_t *fw);
uint32_t car_fw_send_errors(const car_fw_t *fw); /* frames car_fw_step could not queue (no TX slot) */
uint8_t car_fw_challenge(const car_fw_t *fw);
int car_fw_clear_refused(const car_fw_t *fw);
bool car_fw_clock_ok(const car_fw_t *fw);
size_t car_fw_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif
