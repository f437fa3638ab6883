/**
 * @file car_fw.c
 *
 * @brief The car's firmware core (see car_fw.h). Each block names the Python it ports.
 */

#include <string.h>

#include "car_e2e.h"
#include "car_fw.h"

#define STATE_BOOT CAR_CAR_STATUS_STATE_BOOT_CHOICE
#define STATE_DISARMED CAR_CAR_STATUS_STATE_DISARMED_CHOICE
#define STATE_ARMED CAR_CAR_STATUS_STATE_ARMED_CHOICE
#define STATE_FAILSAFE CAR_CAR_STATUS_STATE_FAILSAFE_CHOICE
#define STATE_ESTOP CAR_CAR_STATUS_STATE_ESTOP_CHOICE


/* ---- settings (FirmwareConfig.__post_init__, the integer bounds) ----------------------------------- */

/* the servo map: 2..CAR_FW_MAP_POINTS points, angles within +-1.2 rad increasing by >= 1 mrad, commands
 * within -1..1 not decreasing */
static bool servo_map_ok(const car_fw_config_t *c)
{
    uint32_t i;
    bool ok = (c->servo_points >= 2u) && (c->servo_points <= CAR_FW_MAP_POINTS);

    for (i = 0u; ok && (i < c->servo_points); i++) {
        ok = (c->servo_angle_raw[i] >= -12000) && (c->servo_angle_raw[i] <= 12000) && (c->servo_command[i] >= -1000) &&
             (c->servo_command[i] <= 1000) &&
             ((i == 0u) || (((int32_t)c->servo_angle_raw[i] - (int32_t)c->servo_angle_raw[i - 1u] >= 10) &&
                            (c->servo_command[i] >= c->servo_command[i - 1u])));
    }
    return ok;
}

/* a pulse's neutral 1000..2000 us and travel 100..1000 us, neutral +- travel within 500..2500 us */
static bool pulse_ok(uint16_t neutral, uint16_t travel)
{
    uint32_t n = neutral;
    uint32_t t = travel;

    return (n >= 1000u) && (n <= 2000u) && (t >= 100u) && (t <= 1000u) && (n >= (t + 500u)) && ((n + t) <= 2500u);
}

int car_fw_config_check(const car_fw_config_t *c)
{
    if (c->brake_timeout == 0u || c->drive_timeout == 0u || c->heartbeat_timeout == 0u) {
        return -1;
    }
    if (c->max_delta_counter < 1u || c->max_delta_counter > 3u) {
        return -2;
    }
    if (c->error_window < 4u || c->error_window > CAR_FW_WINDOW_MAX) {
        return -3;
    }
    if (c->error_budget > (c->error_window - 1u) / 2u) {
        return -4;
    }
    if (c->version[0] > 15u || c->version[1] > 63u || c->version[2] > 63u) {
        return -5;
    }
    if (c->error_leak_frames < 17u || c->error_leak_frames > 96u) {
        return -6;
    }
    if (c->error_leak_budget < 2u || c->error_leak_budget > 16u) {
        return -7;
    }
    if (c->challenge_period == 0u || c->arm_lockout == 0u || c->tick_period == 0u) {
        return -8;
    }
    if (!servo_map_ok(c)) {
        return -9;
    }
    if (!pulse_ok(c->servo_neutral_us, c->servo_travel_us) || !pulse_ok(c->esc_neutral_us, c->esc_travel_us)) {
        return -10;
    }
    return 0;
}

/* ---- receive checks (rx_check.RxChecker) ------------------------------------------------------------ */

/* now - then, negative when `then` is later: the finer calls may see a frame stamped after the tick that
 * follows it (the host's receive clock runs ahead of the tick clock), and the reference then counts the
 * frame as fresh. A board's car_fw_step never goes back in time. */
static int64_t elapsed(uint64_t now, uint64_t then)
{
    return now >= then ? (int64_t)(now - then) : -(int64_t)(then - now);
}

static bool timed_out(const car_fw_track_t *t, uint64_t now)
{
    return t->cyclic && (!t->has_ok || elapsed(now, t->last_ok) > (int64_t)t->timeout);
}

/* The exported accessors take an index from outside (ctypes, a debugger): one out of range reads nothing. */
static bool rx_ok(int rx)
{
    return (rx >= 0) && (rx < (int)CAR_FW_RX_COUNT);
}

bool car_fw_rx_timed_out(const car_fw_t *fw, int rx, uint64_t now)
{
    return rx_ok(rx) && timed_out(&fw->rx[rx], now);
}

bool car_fw_rx_valid(const car_fw_t *fw, int rx, uint64_t now)
{
    const car_fw_track_t *t;

    if (!rx_ok(rx)) {
        return false;
    }
    t = &fw->rx[rx];
    if (!t->cyclic) {
        return t->has_latest && t->last_status != CAR_E2E_ERROR &&
               t->last_status != CAR_E2E_REPEATED;
    }
    return t->sm.state == CAR_E2E_VALID && !timed_out(t, now);
}

int car_fw_rx_state(const car_fw_t *fw, int rx)
{
    if (!rx_ok(rx)) {
        return (int)CAR_E2E_NODATA;
    }
    return fw->rx[rx].cyclic ? (int)fw->rx[rx].sm.state : (int)CAR_E2E_VALID;
}

/* A cyclic frame silent for its timeout goes back to NODATA, keeping its counter reference (_expire). */
static void expire(car_fw_track_t *t, uint64_t now)
{
    if (t->cyclic && t->sm.state != CAR_E2E_NODATA && t->has_frame &&
        elapsed(now, t->last_frame) > (int64_t)t->timeout) {
        car_e2e_sm_reset(&t->sm);
    }
    t->last_frame = now;
    t->has_frame = true;
}

static int supervise(car_fw_t *fw, car_fw_track_t *t, car_e2e_status_t status)
{
    return t->cyclic ? (int)car_e2e_sm_add(&t->sm, &fw->supervision, status) : (int)CAR_E2E_VALID;
}

static void count_fault(car_fw_counts_t *c, int fault)
{
    switch (fault) {
    case CAR_FW_FAULT_WRONG_LENGTH: c->wrong_length++; break;
    case CAR_FW_FAULT_BAD_CRC: c->bad_crc++; break;
    case CAR_FW_FAULT_OUT_OF_RANGE: c->out_of_range++; break;
    case CAR_FW_FAULT_COUNTER_REPEATED: c->counter_repeated++; break;
    case CAR_FW_FAULT_COUNTER_JUMP: c->counter_jump++; break;
    case CAR_FW_FAULT_STALE_CHALLENGE: c->stale_challenge++; break;
    default: break;
    }
}

static int reject(car_fw_t *fw, car_fw_track_t *t, int fault, car_e2e_status_t status)
{
    count_fault(&t->counts, fault);
    (void)supervise(fw, t, status);
    t->last_status = (uint8_t)status;
    return fault;
}

/* Decoded received frames, raw: the scratch union of one check. */
typedef union {
    struct car_rig_command_t command;
    struct car_brake_cmd_t brake;
    struct car_drive_cmd_t drive;
    struct car_rig_heartbeat_t heartbeat;
} rx_frame_t;

static int rx_index(uint32_t id)
{
    switch (id) {
    case CAR_RIG_COMMAND_FRAME_ID: return CAR_FW_RX_RIG_COMMAND;
    case CAR_BRAKE_CMD_FRAME_ID: return CAR_FW_RX_BRAKE_CMD;
    case CAR_DRIVE_CMD_FRAME_ID: return CAR_FW_RX_DRIVE_CMD;
    case CAR_RIG_HEARTBEAT_FRAME_ID: return CAR_FW_RX_RIG_HEARTBEAT;
    default: return -1;
    }
}

static const uint8_t RX_LENGTH[CAR_FW_RX_COUNT] = {
    CAR_RIG_COMMAND_LENGTH, CAR_BRAKE_CMD_LENGTH, CAR_DRIVE_CMD_LENGTH, CAR_RIG_HEARTBEAT_LENGTH};
static const uint8_t RX_DATA_ID[CAR_FW_RX_COUNT] = {
    CAR_RIG_COMMAND_E2E_DATA_ID, CAR_BRAKE_CMD_E2E_DATA_ID, CAR_DRIVE_CMD_E2E_DATA_ID,
    CAR_RIG_HEARTBEAT_E2E_DATA_ID};

/* Unpack and range-check (Codec.decode after the CRC); false if a signal is outside its DBC range. The
 * counter was read by car_e2e_check. */
static bool unpack_in_range(int rx, const uint8_t *data, rx_frame_t *f)
{
    switch (rx) {
    case CAR_FW_RX_RIG_COMMAND:
        (void)car_rig_command_unpack(&f->command, data, CAR_RIG_COMMAND_LENGTH);
        return car_rig_command_command_is_in_range(f->command.command) &&
               car_rig_command_session_token_is_in_range(f->command.session_token);
    case CAR_FW_RX_BRAKE_CMD:
        (void)car_brake_cmd_unpack(&f->brake, data, CAR_BRAKE_CMD_LENGTH);
        return car_brake_cmd_brake_duty_fl_is_in_range(f->brake.brake_duty_fl) &&
               car_brake_cmd_brake_duty_fr_is_in_range(f->brake.brake_duty_fr) &&
               car_brake_cmd_brake_duty_rl_is_in_range(f->brake.brake_duty_rl) &&
               car_brake_cmd_brake_duty_rr_is_in_range(f->brake.brake_duty_rr);
    case CAR_FW_RX_DRIVE_CMD:
        (void)car_drive_cmd_unpack(&f->drive, data, CAR_DRIVE_CMD_LENGTH);
        return car_drive_cmd_steer_cmd_rad_is_in_range(f->drive.steer_cmd_rad) &&
               car_drive_cmd_throttle_is_in_range(f->drive.throttle);
    default:
        (void)car_rig_heartbeat_unpack(&f->heartbeat, data, CAR_RIG_HEARTBEAT_LENGTH);
        return car_rig_heartbeat_rig_state_is_in_range(f->heartbeat.rig_state) &&
               car_rig_heartbeat_estop_is_in_range(f->heartbeat.estop);
    }
}

static void keep_latest(car_fw_t *fw, int rx, const rx_frame_t *f)
{
    switch (rx) {
    case CAR_FW_RX_RIG_COMMAND: fw->command = f->command; break;
    case CAR_FW_RX_BRAKE_CMD: fw->brake = f->brake; break;
    case CAR_FW_RX_DRIVE_CMD: fw->drive = f->drive; break;
    default: fw->heartbeat = f->heartbeat; break;
    }
}

/* RxChecker.check: the fault of one frame (0 = new valid data); *intact tells whether its integrity
 * was good (status not ERROR), and f then holds its content. */
static int rx_check(car_fw_t *fw, const car_can_frame_t *frame, uint64_t now, int *rx_out, bool *intact,
                    rx_frame_t *f)
{
    int rx = rx_index(frame->id);
    car_fw_track_t *t;
    uint8_t reference;
    car_e2e_status_t status;
    uint64_t fresh;

    *intact = false;
    *rx_out = rx;
    if (frame->flags != 0u || rx < 0) {
        fw->unknown_id++;
        return CAR_FW_FAULT_UNKNOWN_ID;
    }
    t = &fw->rx[rx];
    expire(t, now);
    /* length and CRC, then the counter, by car_e2e_check; the reference moves only once the ranges are good */
    reference = t->reference;
    status = car_e2e_check(frame->data, frame->dlc, RX_LENGTH[rx], RX_DATA_ID[rx], fw->config.max_delta_counter,
                           &reference);
    if (status == CAR_E2E_ERROR) {
        return reject(fw, t, frame->dlc != RX_LENGTH[rx] ? CAR_FW_FAULT_WRONG_LENGTH : CAR_FW_FAULT_BAD_CRC,
                      CAR_E2E_ERROR);
    }
    if (!unpack_in_range(rx, frame->data, f)) {
        return reject(fw, t, CAR_FW_FAULT_OUT_OF_RANGE, CAR_E2E_ERROR);
    }
    /* freshness (RxChecker's freshness check): BRAKE_CMD must echo a live challenge, else it is not intact */
#ifndef CAR_FW_BROKEN_NO_FRESHNESS /* a deliberately broken build: the differential and replay tests must catch it */
    if (rx == CAR_FW_RX_BRAKE_CMD && f->brake.challenge != fw->challenge && f->brake.challenge != fw->challenge_prev) {
#else
    if (0) {
#endif
        return reject(fw, t, CAR_FW_FAULT_STALE_CHALLENGE, CAR_E2E_ERROR);
    }
    /* an echo of the previous challenge only is fresh no later than when that one was superseded
     * (e2e.Challenge.fresh_as_of): a replay holds the brakes at most watchdog + one period */
    fresh = now;
#ifndef CAR_FW_BROKEN_PREVIOUS_FRESH_NOW /* a deliberately broken build: the freshness-bound tests must catch it */
    if (rx == CAR_FW_RX_BRAKE_CMD && f->brake.challenge != fw->challenge && fw->challenge_at < now) {
        fresh = fw->challenge_at;
    }
#endif
    *intact = true;
#ifdef CAR_FW_BROKEN_REPEAT_IS_NEW /* a deliberately broken build: the differential test must catch it */
    if (status == CAR_E2E_REPEATED) {
        status = CAR_E2E_OK;
    }
#endif
    if (status == CAR_E2E_REPEATED) {
        return reject(fw, t, CAR_FW_FAULT_COUNTER_REPEATED, status);
    }
    t->reference = reference;
    if (status == CAR_E2E_WRONGSEQUENCE && t->cyclic) {
        return reject(fw, t, CAR_FW_FAULT_COUNTER_JUMP, status);
    }
    if (t->cyclic && car_e2e_sm_add(&t->sm, &fw->supervision, status) != CAR_E2E_VALID) {
        t->last_status = (uint8_t)status;
        t->counts.not_valid++;
        return CAR_FW_FAULT_NOT_VALID;
    }
    t->last_status = (uint8_t)status;
    t->last_ok = fresh;
    t->has_ok = true;
    t->has_latest = true;
    keep_latest(fw, rx, f);
    t->counts.accepted++;
    return CAR_FW_FAULT_NONE;
}

static car_fw_counts_t totals(const car_fw_t *fw)
{
    car_fw_counts_t sum;
    int i;

    (void)memset(&sum, 0, sizeof(sum));
    for (i = 0; i < CAR_FW_RX_COUNT; i++) {
        const car_fw_counts_t *c = &fw->rx[i].counts;
        sum.accepted += c->accepted;
        sum.bad_crc += c->bad_crc;
        sum.wrong_length += c->wrong_length;
        sum.out_of_range += c->out_of_range;
        sum.counter_repeated += c->counter_repeated;
        sum.counter_jump += c->counter_jump;
        sum.not_valid += c->not_valid;
        sum.stale_challenge += c->stale_challenge;
    }
    return sum;
}

uint32_t car_fw_rejected(const car_fw_t *fw)
{
    car_fw_counts_t s = totals(fw);

    return s.bad_crc + s.wrong_length + s.out_of_range + s.counter_repeated + s.counter_jump + s.stale_challenge +
           fw->unknown_id;
}

/* ---- the state machine (firmware.Firmware) ---------------------------------------------------------- */

static void new_token(car_fw_t *fw)
{
    uint16_t old = fw->token;

    while (fw->token == 0u || fw->token == old) {
        fw->token = car_hal_random16(fw->hal);
    }
}

/* ---- the freshness challenge (e2e.Challenge) --------------------------------------------------------- */

static bool challenge_used(const car_fw_t *fw, uint32_t v)
{
    return (fw->challenge_used[v >> 3] & (uint8_t)(1u << (v & 7u))) != 0u;
}

static void challenge_mark(car_fw_t *fw, uint32_t v, bool used)
{
    if (used) {
        fw->challenge_used[v >> 3] |= (uint8_t)(1u << (v & 7u));
    } else {
        fw->challenge_used[v >> 3] &= (uint8_t)~(1u << (v & 7u));
    }
}

/* The (random mod free)-th value of 1..255 not among the last CAR_FW_CHALLENGE_HISTORY issued becomes the
 * current challenge; the current one becomes the previous one. Bounded: one draw, one pass over 255 values. */
static void challenge_issue(car_fw_t *fw)
{
    uint32_t k = (uint32_t)car_hal_random16(fw->hal) % (CAR_FW_CHALLENGE_VALUES - fw->challenge_count);
    uint32_t value = 0u;
    uint32_t v;

    for (v = 1u; v <= CAR_FW_CHALLENGE_VALUES && value == 0u; v++) {
        if (!challenge_used(fw, v)) {
            if (k == 0u) {
                value = v;
            } else {
                k--;
            }
        }
    }
    if (fw->challenge_count == CAR_FW_CHALLENGE_HISTORY) {
        challenge_mark(fw, fw->challenge_ring[fw->challenge_top], false);
    } else {
        fw->challenge_count++;
    }
    fw->challenge_ring[fw->challenge_top] = (uint8_t)value;
    challenge_mark(fw, value, true);
    fw->challenge_top = (uint8_t)((fw->challenge_top + 1u) % CAR_FW_CHALLENGE_HISTORY);
    fw->challenge_prev = fw->challenge;
    fw->challenge = (uint8_t)value;
}

/* Firmware._rotate_challenge: one draw per challenge period, however late the tick. */
static void rotate_challenge(car_fw_t *fw, uint64_t now)
{
    if (now >= fw->challenge_next) {
        challenge_issue(fw);
        fw->challenge_at = now;
        fw->challenge_next = (now - fw->challenge_next < fw->config.challenge_period ? fw->challenge_next : now) +
                             fw->config.challenge_period;
    }
}

static void go(car_fw_t *fw, uint8_t state)
{
    if (state != fw->state) {
        fw->transitions++;
        fw->latched = 0u;
        fw->state = state;
        if (state == STATE_ARMED) {
            fw->brake_score = 0u;
        }
        new_token(fw);
    }
}

static bool estop_requested(const car_fw_t *fw)
{
    return fw->rx[CAR_FW_RX_RIG_HEARTBEAT].has_latest && fw->heartbeat.estop == 1u;
}

static uint8_t stale(const car_fw_t *fw, uint64_t now)
{
    uint8_t causes = 0u;

    if (timed_out(&fw->rx[CAR_FW_RX_BRAKE_CMD], now)) {
        causes |= CAR_FW_CAUSE_BRAKE_TIMEOUT;
    }
    if (timed_out(&fw->rx[CAR_FW_RX_DRIVE_CMD], now)) {
        causes |= CAR_FW_CAUSE_DRIVE_TIMEOUT;
    }
    if (timed_out(&fw->rx[CAR_FW_RX_RIG_HEARTBEAT], now)) {
        causes |= CAR_FW_CAUSE_HEARTBEAT_TIMEOUT;
    }
    return causes;
}

/* Firmware._token_refusal: repeated, locked out (nothing compared), or a wrong token (starts the lockout);
 * CAR_FW_ARM_OK if the command's content may count. */
static uint8_t token_refusal(car_fw_t *fw, uint16_t token, bool is_new, uint64_t now)
{
    if (!is_new) {
        return CAR_FW_ARM_REPEATED;
    }
    if (now < fw->lockout_until) {
        return CAR_FW_ARM_LOCKED;
    }
    if (token != fw->token) {
#ifndef CAR_FW_BROKEN_NO_LOCKOUT /* a deliberately broken build: the differential and lockout tests must catch it */
        fw->lockout_until = now + fw->config.arm_lockout;
#endif
        return CAR_FW_ARM_TOKEN;
    }
    return CAR_FW_ARM_OK;
}

/* Firmware._unsafe_to_clear */
static uint8_t unsafe_to_clear(const car_fw_t *fw)
{
    const car_fw_track_t *brake = &fw->rx[CAR_FW_RX_BRAKE_CMD];
    const car_fw_track_t *drive = &fw->rx[CAR_FW_RX_DRIVE_CMD];

    if (estop_requested(fw)) {
        return CAR_FW_CLEAR_ESTOP;
    }
    if (!fw->has_wheel || fw->wheel_raw_max > CAR_FW_CLEAR_WHEEL_RAW) {
        return CAR_FW_CLEAR_WHEELS;
    }
    if (brake->has_latest && (fw->brake.brake_duty_fl != 0u || fw->brake.brake_duty_fr != 0u ||
                              fw->brake.brake_duty_rl != 0u || fw->brake.brake_duty_rr != 0u)) {
        return CAR_FW_CLEAR_BRAKE;
    }
    if (drive->has_latest && fw->drive.throttle != 0) {
        return CAR_FW_CLEAR_THROTTLE;
    }
    return CAR_FW_CLEAR_OK;
}

/* Firmware._clear: FAILSAFE or ESTOP -> DISARMED on a new CLEAR with the current token; E-stop only when safe. */
static void clear(car_fw_t *fw, uint16_t token, bool is_new, uint64_t now)
{
    static const uint8_t FROM_TOKEN[] = {CAR_FW_CLEAR_OK, CAR_FW_CLEAR_REPEATED, CAR_FW_CLEAR_TOKEN, 0u, 0u, 0u,
                                         CAR_FW_CLEAR_LOCKED};
    uint8_t why = FROM_TOKEN[token_refusal(fw, token, is_new, now)];

    if (why == CAR_FW_CLEAR_OK && fw->state == STATE_ESTOP) {
        why = unsafe_to_clear(fw);
#ifdef CAR_FW_BROKEN_UNSAFE_CLEAR /* a deliberately broken build: the differential and CLEAR tests must catch it */
        why = why == CAR_FW_CLEAR_ESTOP ? why : CAR_FW_CLEAR_OK;
#endif
    }
    fw->clear_refused = why;
    if (why == CAR_FW_CLEAR_OK) {
        go(fw, STATE_DISARMED);
    } else if (why != CAR_FW_CLEAR_LOCKED) {
        new_token(fw);
    } else {
        /* locked out: no token was compared, so it stays (Firmware._clear) */
    }
}

static void arm(car_fw_t *fw, uint16_t token, bool is_new, uint64_t now)
{
    bool all_valid = car_fw_rx_valid(fw, CAR_FW_RX_BRAKE_CMD, now) &&
                     car_fw_rx_valid(fw, CAR_FW_RX_DRIVE_CMD, now) &&
                     car_fw_rx_valid(fw, CAR_FW_RX_RIG_HEARTBEAT, now);
    uint8_t refused;

    if (fw->state == STATE_ARMED) {
        return;
    }
    refused = token_refusal(fw, token, is_new, now);
    if (refused != CAR_FW_ARM_OK) {
        fw->arm_refused = refused;
        if (refused == CAR_FW_ARM_LOCKED) {
            return;
        }
    } else if (!fw->clock_ok) {
        fw->arm_refused = CAR_FW_ARM_CLOCK;
    } else if (fw->state != STATE_DISARMED) {
        fw->arm_refused = CAR_FW_ARM_STATE;
    } else if (estop_requested(fw)) {
        fw->arm_refused = CAR_FW_ARM_ESTOP;
    } else if (!all_valid) {
        fw->arm_refused = CAR_FW_ARM_INVALID;
    } else {
        fw->arm_refused = CAR_FW_ARM_OK;
        go(fw, STATE_ARMED);
        return;
    }
    new_token(fw);
}

static void command(car_fw_t *fw, uint8_t cmd, uint16_t token, bool is_new, uint64_t now)
{
    switch (cmd) {
    case CAR_RIG_COMMAND_COMMAND_ESTOP_CHOICE:
        go(fw, STATE_ESTOP);
        break;
    case CAR_RIG_COMMAND_COMMAND_DISARM_CHOICE:
        if (fw->state == STATE_ARMED || fw->state == STATE_FAILSAFE) {
            go(fw, STATE_DISARMED);
        }
        break;
    case CAR_RIG_COMMAND_COMMAND_CLEAR_CHOICE:
        if (fw->state == STATE_ESTOP || fw->state == STATE_FAILSAFE) {
            clear(fw, token, is_new, now);
        }
        break;
    case CAR_RIG_COMMAND_COMMAND_ARM_CHOICE:
        arm(fw, token, is_new, now);
        break;
    default:
        break;
    }
}

/* Firmware._score: a BRAKE_CMD frame into the error score; a new valid one drains 1 (not below 0), any other
 * adds error_leak_frames, saturating one step above the limit (at most 17 x 96 = 1632: fits 16 bits). */
static void score(car_fw_t *fw, int fault)
{
    uint16_t leak = fw->config.error_leak_frames;
    uint16_t cap = (uint16_t)((fw->config.error_leak_budget + 1u) * leak);

    if (fault == CAR_FW_FAULT_NONE) {
        if (fw->brake_score > 0u) {
            fw->brake_score--;
        }
    } else {
#ifdef CAR_FW_BROKEN_NO_LEAK /* a deliberately broken build: the replay and differential tests must catch it */
        leak = 0u;
#endif
        fw->brake_score = (uint16_t)(fw->brake_score > cap - leak ? cap : fw->brake_score + leak);
    }
}

int car_fw_receive(car_fw_t *fw, const car_can_frame_t *frame, uint64_t now)
{
    rx_frame_t f;
    bool intact;
    int rx;
    int fault;

    (void)memset(&f, 0, sizeof(f)); /* a frame that fails its CRC is never unpacked: f holds no stack garbage */
    fault = rx_check(fw, frame, now, &rx, &intact, &f);

    /* an extended, remote or error frame with BRAKE_CMD's ID is no BRAKE_CMD (the reference names it unknown) */
    if (rx == CAR_FW_RX_BRAKE_CMD && fault != CAR_FW_FAULT_UNKNOWN_ID) {
        score(fw, fault);
    }
    if (!intact) {
        return fault;
    }
    if (rx == CAR_FW_RX_RIG_HEARTBEAT && f.heartbeat.estop == 1u) {
        go(fw, STATE_ESTOP);
    } else if (rx == CAR_FW_RX_RIG_COMMAND) {
        command(fw, f.command.command, f.command.session_token, fault == CAR_FW_FAULT_NONE, now);
    }
    return fault;
}

/* firmware.servo_command_permille: the servo command (per mille) for a road-wheel angle (0.0001 rad) through the
 * settings' map, held at the lock; rounded half up, every term non-negative (the map increases) */
static int32_t servo_command(const car_fw_config_t *c, int32_t angle)
{
    uint32_t last = (uint32_t)c->servo_points - 1u;
    uint32_t i = 1u;
    int32_t out;

    if (angle <= c->servo_angle_raw[0]) {
        out = c->servo_command[0];
    } else if (angle >= c->servo_angle_raw[last]) {
        out = c->servo_command[last]; /* the lock */
    } else {
        int32_t a0;
        int32_t a1;
        int32_t c0;
        while ((i < last) && (angle > c->servo_angle_raw[i])) {
            i++;
        }
        a0 = c->servo_angle_raw[i - 1u];
        a1 = c->servo_angle_raw[i];
        c0 = c->servo_command[i - 1u];
        out = c0 + ((((int32_t)c->servo_command[i] - c0) * (angle - a0)) + ((a1 - a0) / 2)) / (a1 - a0);
    }
    return out;
}

/* firmware.pulse_us: neutral + per_mille / 1000 x travel (us), rounded half away from zero */
static uint16_t pulse(uint16_t neutral, uint16_t travel, int32_t per_mille)
{
    int32_t offset = per_mille * (int32_t)travel;
    int32_t us = (offset >= 0) ? ((offset + 500) / 1000) : -((500 - offset) / 1000);
    int32_t sum = (int32_t)neutral + us;

    return (uint16_t)sum;
}

void car_fw_update(car_fw_t *fw, uint64_t now, car_fw_demand_t *demand)
{
    rotate_challenge(fw, now);
    if (fw->state == STATE_BOOT && elapsed(now, fw->start) >= (int64_t)fw->config.boot_time) {
        go(fw, STATE_DISARMED);
    }
    if (fw->state == STATE_ARMED) {
        uint8_t causes = stale(fw, now);
#ifdef CAR_FW_BROKEN_IGNORE_BUDGET /* a deliberately broken build: the differential test must catch it */
        if (0) {
#else
        if (fw->rx[CAR_FW_RX_BRAKE_CMD].sm.state == CAR_E2E_INVALID) {
#endif
            causes |= CAR_FW_CAUSE_BRAKE_INVALID;
        }
        if (fw->brake_score > (uint16_t)(fw->config.error_leak_budget * fw->config.error_leak_frames)) {
            causes |= CAR_FW_CAUSE_BRAKE_SCORE;
        }
        if (causes != 0u) {
            go(fw, STATE_FAILSAFE);
            fw->latched = causes;
        }
    }
    if (fw->state != STATE_ARMED) {
        /* brakes released, throttle zero, the road wheels held straight (the map's command at 0 rad) */
        (void)memset(demand, 0, sizeof(*demand));
    } else {
        demand->brake_duty[0] = fw->brake.brake_duty_fl;
        demand->brake_duty[1] = fw->brake.brake_duty_fr;
        demand->brake_duty[2] = fw->brake.brake_duty_rl;
        demand->brake_duty[3] = fw->brake.brake_duty_rr;
        demand->steer_raw = fw->drive.steer_cmd_rad;
        demand->throttle_raw = fw->drive.throttle;
    }
    demand->servo_pulse_us = pulse(fw->config.servo_neutral_us, fw->config.servo_travel_us,
                                   servo_command(&fw->config, demand->steer_raw));
    demand->esc_pulse_us = pulse(fw->config.esc_neutral_us, fw->config.esc_travel_us, demand->throttle_raw);
}

/* ---- the frames the car sends (EmulatedCar._frame, Firmware.status_values / diag_values) ------------ */

static int16_t clamp16(int32_t value, int32_t low, int32_t high)
{
    return (int16_t)(value < low ? low : (value > high ? high : value));
}

/* Raw limits of the sensor signals (car.dbc): 14-bit accel and gyro, 13-bit wheel speed, steer +-1.5 rad. */
#define RAW14_MIN (-8192)  /* the raw range of a 14-bit signed signal (IMU_ACCEL and IMU_GYRO axes) */
#define RAW14_MAX (8191)
#define WHEEL_MIN (-4096)
#define WHEEL_MAX (4095)
#define STEER_MIN (-15000)
#define STEER_MAX (15000)
#define BATTERY_MAX (1023)

static uint16_t saturate_diag(uint32_t value)
{
    return (uint16_t)(value > CAR_FW_DIAG_MAX ? CAR_FW_DIAG_MAX : value);
}

static int pack_status(car_fw_t *fw, uint64_t now, int32_t battery, uint8_t *data)
{
    struct car_car_status_t m;
    uint8_t causes = (uint8_t)(stale(fw, now) | fw->latched);
    uint32_t rejected = car_fw_rejected(fw);
    int32_t battery_raw = battery < 0 ? 0 : (battery > BATTERY_MAX ? BATTERY_MAX : battery);

    (void)car_car_status_init(&m);
    m.state = fw->state;
    m.fault_brake_cmd_timeout = (causes & CAR_FW_CAUSE_BRAKE_TIMEOUT) != 0u;
    m.fault_drive_cmd_timeout = (causes & CAR_FW_CAUSE_DRIVE_TIMEOUT) != 0u;
    m.fault_rig_heartbeat_timeout = (causes & CAR_FW_CAUSE_HEARTBEAT_TIMEOUT) != 0u;
    m.fault_estop_requested = estop_requested(fw) || fw->state == STATE_ESTOP;
    m.fault_arm_refused = fw->arm_refused != CAR_FW_ARM_OK;
    m.fault_brake_cmd_invalid = (causes & (CAR_FW_CAUSE_BRAKE_INVALID | CAR_FW_CAUSE_BRAKE_SCORE)) != 0u ||
                                fw->rx[CAR_FW_RX_BRAKE_CMD].sm.state == CAR_E2E_INVALID;
    m.fault_clear_refused = fw->clear_refused != CAR_FW_CLEAR_OK;
    m.fault_clock = !fw->clock_ok || (fw->latched & CAR_FW_CAUSE_CLOCK) != 0u;
    m.fault_frame_rejected = rejected != fw->rejected_at_status;
    m.fault_low_battery = battery_raw < (int32_t)fw->config.low_battery_raw;
    m.battery_v = (uint16_t)battery_raw;
    m.session_token = fw->token;
    m.counter = fw->tx_counter[CAR_FW_TX_CAR_STATUS];
    fw->rejected_at_status = rejected;
    return car_car_status_pack(data, &m, 8u);
}

static int pack_diag(car_fw_t *fw, uint8_t *data)
{
    struct car_car_diag_t m;
    car_fw_counts_t s = totals(fw);

    (void)car_car_diag_init(&m);
    m.counter = fw->tx_counter[CAR_FW_TX_CAR_DIAG];
    m.fw_major = fw->config.version[0];
    m.fw_minor = fw->config.version[1];
    m.fw_patch = fw->config.version[2];
    m.rejected_crc = saturate_diag(s.bad_crc);
    m.rejected_counter = saturate_diag(s.counter_repeated + s.counter_jump);
    m.rejected_other = saturate_diag(s.wrong_length + fw->unknown_id + s.out_of_range + s.not_valid +
                                     s.stale_challenge);
    return car_car_diag_pack(data, &m, 8u);
}

static int pack_ident(car_fw_t *fw, uint8_t *data)
{
    struct car_fw_ident_t m;

    (void)car_fw_ident_init(&m);
    m.counter = fw->tx_counter[CAR_FW_TX_FW_IDENT];
    m.fw_major = fw->config.version[0];
    m.fw_minor = fw->config.version[1];
    m.fw_patch = fw->config.version[2];
    m.source_hash = fw->config.source_hash;
    return car_fw_ident_pack(data, &m, 8u);
}

static uint16_t magnitude(int16_t v)
{
    return (uint16_t)(v < 0 ? -(int32_t)v : (int32_t)v);
}

/* Firmware.sensor_values: the largest |wheel speed| of a WHEEL_SPEED frame (CLEAR needs the car stopped). */
static uint16_t wheel_max(const struct car_wheel_speed_t *m)
{
    uint16_t a = magnitude(m->wheel_speed_fl_radps);
    uint16_t b = magnitude(m->wheel_speed_fr_radps);
    uint16_t c = magnitude(m->wheel_speed_rl_radps);
    uint16_t d = magnitude(m->wheel_speed_rr_radps);
    uint16_t ab = a > b ? a : b;
    uint16_t cd = c > d ? c : d;

    return ab > cd ? ab : cd;
}

static int pack_sensor(car_fw_t *fw, int tx, const car_fw_sensors_t *s, uint8_t *data)
{
    uint8_t counter = fw->tx_counter[tx];

    switch (tx) {
    case CAR_FW_TX_IMU_ACCEL: {
        struct car_imu_accel_t m;
        (void)car_imu_accel_init(&m);
        m.counter = counter;
        m.accel_x_mps2 = clamp16(s->accel[0], RAW14_MIN, RAW14_MAX);
        m.accel_y_mps2 = clamp16(s->accel[1], RAW14_MIN, RAW14_MAX);
        m.accel_z_mps2 = clamp16(s->accel[2], RAW14_MIN, RAW14_MAX);
        m.challenge = fw->challenge;
        return car_imu_accel_pack(data, &m, 8u);
    }
    case CAR_FW_TX_IMU_GYRO: {
        struct car_imu_gyro_t m;
        (void)car_imu_gyro_init(&m);
        m.counter = counter;
        m.gyro_x_radps = clamp16(s->gyro[0], RAW14_MIN, RAW14_MAX);
        m.gyro_y_radps = clamp16(s->gyro[1], RAW14_MIN, RAW14_MAX);
        m.gyro_z_radps = clamp16(s->gyro[2], RAW14_MIN, RAW14_MAX);
        return car_imu_gyro_pack(data, &m, 8u);
    }
    case CAR_FW_TX_WHEEL_SPEED: {
        struct car_wheel_speed_t m;
        (void)car_wheel_speed_init(&m);
        m.counter = counter;
        m.wheel_speed_fl_radps = clamp16(s->wheel_speed[0], WHEEL_MIN, WHEEL_MAX);
        m.wheel_speed_fr_radps = clamp16(s->wheel_speed[1], WHEEL_MIN, WHEEL_MAX);
        m.wheel_speed_rl_radps = clamp16(s->wheel_speed[2], WHEEL_MIN, WHEEL_MAX);
        m.wheel_speed_rr_radps = clamp16(s->wheel_speed[3], WHEEL_MIN, WHEEL_MAX);
        fw->wheel_raw_max = wheel_max(&m);
        fw->has_wheel = true;
        return car_wheel_speed_pack(data, &m, 8u);
    }
    default: {
        struct car_steer_meas_t m;
        (void)car_steer_meas_init(&m);
        m.counter = counter;
        m.steer_angle_rad = clamp16(s->steer, STEER_MIN, STEER_MAX);
        return car_steer_meas_pack(data, &m, 8u);
    }
    }
}

static const uint32_t TX_ID[CAR_FW_TX_COUNT] = {
    CAR_IMU_ACCEL_FRAME_ID, CAR_IMU_GYRO_FRAME_ID, CAR_WHEEL_SPEED_FRAME_ID, CAR_STEER_MEAS_FRAME_ID,
    CAR_CAR_STATUS_FRAME_ID, CAR_CAR_DIAG_FRAME_ID, CAR_FW_IDENT_FRAME_ID};
static const uint8_t TX_DATA_ID[CAR_FW_TX_COUNT] = {
    CAR_IMU_ACCEL_E2E_DATA_ID, CAR_IMU_GYRO_E2E_DATA_ID, CAR_WHEEL_SPEED_E2E_DATA_ID,
    CAR_STEER_MEAS_E2E_DATA_ID, CAR_CAR_STATUS_E2E_DATA_ID, CAR_CAR_DIAG_E2E_DATA_ID, CAR_FW_IDENT_E2E_DATA_ID};

void car_fw_frame(car_fw_t *fw, int tx, uint64_t now, const car_fw_sensors_t *sensors, car_can_frame_t *out)
{
    static const car_fw_sensors_t NO_SENSORS; /* all zero: what a NULL `sensors` reads */
    const car_fw_sensors_t *s = sensors != NULL ? sensors : &NO_SENSORS;
    int length;

    (void)memset(out, 0, sizeof(*out));
    if (tx < 0 || tx >= (int)CAR_FW_TX_COUNT) {
        return; /* no such frame: id 0, dlc 0 */
    }
    if (tx == CAR_FW_TX_CAR_STATUS) {
        length = pack_status(fw, now, s->battery, out->data);
    } else if (tx == CAR_FW_TX_CAR_DIAG) {
        length = pack_diag(fw, out->data);
    } else if (tx == CAR_FW_TX_FW_IDENT) {
        length = pack_ident(fw, out->data);
    } else {
        length = pack_sensor(fw, tx, s, out->data);
    }
    out->id = TX_ID[tx];
    out->dlc = (uint8_t)length;
    (void)car_e2e_protect(out->data, (size_t)length, TX_DATA_ID[tx]);
    fw->tx_counter[tx] = (uint8_t)((fw->tx_counter[tx] + 1u) & 0x0Fu);
}

/* ---- lifecycle and the board's tick -------------------------------------------------------------------- */

int car_fw_init(car_fw_t *fw, const car_fw_config_t *config, uint64_t now, void *hal)
{
    int check = car_fw_config_check(config);
    int i;

    (void)memset(fw, 0, sizeof(*fw));
    fw->config = *config;
    fw->hal = hal;
    fw->start = now;
    fw->now = now;
    fw->last_hal_us = (uint32_t)now;
    fw->state = STATE_BOOT;
    fw->supervision.window_size = config->error_window;
    fw->supervision.min_ok_init = 2u;
    fw->supervision.max_error_init = 0u;
    fw->supervision.max_error_valid = config->error_budget;
    fw->supervision.min_ok_invalid = (uint8_t)(config->error_window / 2u > 1u ? config->error_window / 2u : 1u);
    fw->supervision.max_error_invalid = (uint8_t)(config->error_budget < 1u ? config->error_budget : 1u);
    for (i = 0; i < CAR_FW_RX_COUNT; i++) {
        car_fw_track_t *t = &fw->rx[i];
        t->cyclic = i != CAR_FW_RX_RIG_COMMAND;
        t->reference = CAR_E2E_NO_REFERENCE;
        t->last_status = CAR_E2E_NONEWDATA;
        car_e2e_sm_reset(&t->sm);
    }
    fw->rx[CAR_FW_RX_BRAKE_CMD].timeout = config->brake_timeout;
    fw->rx[CAR_FW_RX_DRIVE_CMD].timeout = config->drive_timeout;
    fw->rx[CAR_FW_RX_RIG_HEARTBEAT].timeout = config->heartbeat_timeout;
    for (i = 0; i < CAR_FW_TX_COUNT; i++) {
        /* a period of 0 is never due (no division by it: car_fw_step skips the frame before its slot arithmetic) */
        fw->tx_next[i] = config->tx_period[i] != 0u ? (now / config->tx_period[i] + 1u) * config->tx_period[i]
                                                    : UINT64_MAX;
    }
    new_token(fw);
    fw->challenge = 0u;
    challenge_issue(fw);
    fw->challenge_prev = fw->challenge;
    /* challenge_at is set at the first rotation: until then the previous challenge is the current one */
    fw->challenge_next = now + config->challenge_period;
    fw->clock_ok = true;
    return check;
}

void car_fw_step(car_fw_t *fw)
{
    uint32_t hal_us = car_hal_time_us(fw->hal);
    car_can_frame_t frame;
    car_fw_demand_t demand;
    car_fw_sensors_t sensors;
    bool have_sensors = false;
    int tx;

    (void)memset(&sensors, 0, sizeof(sensors)); /* a port's read that leaves a field unwritten sends 0, not stack garbage */
    fw->now += (uint32_t)(hal_us - fw->last_hal_us); /* wrap-safe: the 32-bit difference */
    fw->last_hal_us = hal_us;
    /* the clock check (Firmware.step): over CAR_FW_CLOCK_WINDOW_TICKS ticks the clock must advance half to twice
     * their nominal time; a frozen clock would stop every watchdog, so armed the car fails safe */
    fw->clock_ticks++;
    if (!fw->clock_started) { /* the first step starts the first window */
        fw->clock_started = true;
        fw->clock_ticks = 0u;
        fw->clock_ref = fw->now;
    } else if (fw->clock_ticks >= CAR_FW_CLOCK_WINDOW_TICKS) {
        uint64_t elapsed = fw->now - fw->clock_ref;
        uint64_t nominal = (uint64_t)CAR_FW_CLOCK_WINDOW_TICKS * fw->config.tick_period;
        fw->clock_ok = 2u * elapsed >= nominal && elapsed <= 2u * nominal;
        fw->clock_ticks = 0u;
        fw->clock_ref = fw->now;
    } else {
        /* inside a window: the verdict of the last one stands */
    }
    if (!fw->clock_ok && fw->state == STATE_ARMED) {
        go(fw, STATE_FAILSAFE);
        fw->latched = CAR_FW_CAUSE_CLOCK;
    }
    while (car_hal_can_receive(fw->hal, &frame)) {
        (void)car_fw_receive(fw, &frame, fw->now);
    }
    car_fw_update(fw, fw->now, &demand);
    car_hal_brake_pwm(fw->hal, demand.brake_duty);
    car_hal_steer_drive(fw->hal, demand.servo_pulse_us, demand.esc_pulse_us);
    for (tx = 0; tx < CAR_FW_TX_COUNT; tx++) {
        uint64_t period = fw->config.tx_period[tx];
        if (period == 0u || fw->now < fw->tx_next[tx]) {
            continue;
        }
        /* due once per period slot: the next due time is the first multiple of the period after now
         * (one addition per send; a division only after a stall longer than a period) */
        fw->tx_next[tx] = fw->now - fw->tx_next[tx] < period ? fw->tx_next[tx] + period
                                                             : (fw->now / period + 1u) * period;
        if (!have_sensors) {
            car_hal_read_imu(fw->hal, sensors.accel, sensors.gyro);
            car_hal_read_wheel_speed(fw->hal, sensors.wheel_speed);
            car_hal_read_steer_battery(fw->hal, &sensors.steer, &sensors.battery);
            have_sensors = true;
        }
        car_fw_frame(fw, tx, fw->now, &sensors, &frame);
        if (!car_hal_can_send(fw->hal, &frame)) {
            fw->send_errors++;
        }
    }
}

int car_fw_state(const car_fw_t *fw)
{
    return fw->state;
}

uint16_t car_fw_token(const car_fw_t *fw)
{
    return fw->token;
}

size_t car_fw_sizeof(void)
{
    return sizeof(car_fw_t);
}

void car_fw_counts(const car_fw_t *fw, int rx, car_fw_counts_t *out)
{
    if (rx_ok(rx)) {
        *out = fw->rx[rx].counts;
    } else {
        (void)memset(out, 0, sizeof(*out));
    }
}

uint32_t car_fw_unknown(const car_fw_t *fw)
{
    return fw->unknown_id;
}

int car_fw_latched(const car_fw_t *fw)
{
    return fw->latched;
}

int car_fw_arm_refused(const car_fw_t *fw)
{
    return fw->arm_refused;
}

uint16_t car_fw_brake_score(const car_fw_t *fw)
{
    return fw->brake_score;
}

uint32_t car_fw_send_errors(const car_fw_t *fw)
{
    return fw->send_errors;
}

uint8_t car_fw_challenge(const car_fw_t *fw)
{
    return fw->challenge;
}

int car_fw_clear_refused(const car_fw_t *fw)
{
    return fw->clear_refused;
}

bool car_fw_clock_ok(const car_fw_t *fw)
{
    return fw->clock_ok;
}
