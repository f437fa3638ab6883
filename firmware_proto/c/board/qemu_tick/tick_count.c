/**
 * @file tick_count.c
 *
 * @brief Instructions per firmware tick on an emulated Cortex-M4 (qemu-system-arm -M mps2-an386 -icount).
 *
 * Runs the core (car_fw_step) with an in-memory HAL under a scripted rig: BRAKE_CMD every 1 ms tick,
 * DRIVE_CMD every 5, RIG_HEARTBEAT every 10, ARM at tick 60; at tick 200 (every sent frame due, CAR_DIAG
 * included) a burst of 16 received frames, about what 1 Mbit/s carries in 1 ms; at tick 300 the rig goes
 * silent (the watchdog's fail-safe tick). With -icount the emulated clock advances a fixed time per
 * instruction, so SysTick (core clock) counts instructions; a calibration loop of known length gives the
 * counts per instruction. Prints one line per figure over the UART and exits through semihosting.
 */

#include <stdint.h>
#include <string.h>

#include "car_e2e.h"
#include "car_fw.h"

#define REG(a) (*(volatile uint32_t *)(a))
#define UART_DATA REG(0x40004000u)
#define UART_CTRL REG(0x40004008u)
#define UART_BAUDDIV REG(0x40004010u)
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)

static void put(const char *s)
{
    while (*s != '\0') {
        UART_DATA = (uint32_t)(unsigned char)*s++;
    }
}

static void put_u32(uint32_t v)
{
    char b[11];
    int i = 10;
    b[i] = '\0';
    do {
        b[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v != 0u);
    put(&b[i]);
}

/* ---- an in-memory HAL ---------------------------------------------------------------------------------- */
static uint32_t now_us;
static car_can_frame_t rxq[32];
static uint32_t rx_n, rx_i;
static uint32_t sent;
static uint32_t rng = 0x12345678u;

uint32_t car_hal_time_us(void *ctx) { (void)ctx; return now_us; }
bool car_hal_can_receive(void *ctx, car_can_frame_t *f)
{
    (void)ctx;
    if (rx_i == rx_n) return false;
    *f = rxq[rx_i++];
    return true;
}
bool car_hal_can_send(void *ctx, const car_can_frame_t *f) { (void)ctx; (void)f; sent++; return true; }
void car_hal_brake_pwm(void *ctx, const uint16_t d[4]) { (void)ctx; (void)d; }
void car_hal_steer_drive(void *ctx, uint16_t s, uint16_t t) { (void)ctx; (void)s; (void)t; }
void car_hal_read_imu(void *ctx, int32_t a[3], int32_t g[3])
{
    (void)ctx;
    a[0] = 10; a[1] = -20; a[2] = 1962; g[0] = 1; g[1] = 2; g[2] = 3;
}
void car_hal_read_wheel_speed(void *ctx, int32_t w[4]) { (void)ctx; w[0] = w[1] = w[2] = w[3] = 400; }
void car_hal_read_steer_battery(void *ctx, int32_t *s, int32_t *b) { (void)ctx; *s = 100; *b = 370; }
uint16_t car_hal_random16(void *ctx)
{
    (void)ctx;
    rng ^= rng << 13; rng ^= rng >> 17; rng ^= rng << 5;
    return (uint16_t)rng;
}

/* ---- the rig's frames ---------------------------------------------------------------------------------- */
static uint8_t counters[4];
static car_fw_t fw;

static void push(uint32_t id, uint8_t dlc, uint8_t data_id, int kind, uint16_t arg)
{
    car_can_frame_t *f = &rxq[rx_n++];
    memset(f, 0, sizeof(*f));
    f->id = id;
    f->dlc = dlc;
    if (kind == 0) {
        struct car_brake_cmd_t m = {0};
        m.counter = counters[0]++ & 15u;
        m.brake_duty_fl = m.brake_duty_fr = m.brake_duty_rl = m.brake_duty_rr = 400u;
        m.challenge = fw.challenge; /* the echo of the car's latest challenge, as the rig sends it */
        (void)car_brake_cmd_pack(f->data, &m, 8u);
    } else if (kind == 1) {
        struct car_drive_cmd_t m = {0};
        m.counter = counters[1]++ & 15u;
        m.steer_cmd_rad = 500;
        (void)car_drive_cmd_pack(f->data, &m, 8u);
    } else if (kind == 2) {
        struct car_rig_heartbeat_t m = {0};
        m.counter = counters[2]++ & 15u;
        m.rig_state = 2u;
        (void)car_rig_heartbeat_pack(f->data, &m, 8u);
    } else {
        struct car_rig_command_t m = {0};
        m.counter = counters[3]++ & 15u;
        m.command = CAR_RIG_COMMAND_COMMAND_ARM_CHOICE;
        m.session_token = arg;
        (void)car_rig_command_pack(f->data, &m, 8u);
    }
    (void)car_e2e_protect(f->data, dlc, data_id);
}

#define BRAKE() push(CAR_BRAKE_CMD_FRAME_ID, CAR_BRAKE_CMD_LENGTH, CAR_BRAKE_CMD_E2E_DATA_ID, 0, 0u)
#define DRIVE() push(CAR_DRIVE_CMD_FRAME_ID, CAR_DRIVE_CMD_LENGTH, CAR_DRIVE_CMD_E2E_DATA_ID, 1, 0u)
#define BEAT() push(CAR_RIG_HEARTBEAT_FRAME_ID, CAR_RIG_HEARTBEAT_LENGTH, CAR_RIG_HEARTBEAT_E2E_DATA_ID, 2, 0u)
#define ARM(t) push(CAR_RIG_COMMAND_FRAME_ID, CAR_RIG_COMMAND_LENGTH, CAR_RIG_COMMAND_E2E_DATA_ID, 3, (t))

static uint32_t counts_of(void (*fn)(void))
{
    uint32_t start, end;
    SYST_CVR = 0u;
    start = SYST_CVR;
    fn();
    end = SYST_CVR;
    return (start - end) & 0xFFFFFFu;
}

static void empty(void) {}

static void loop_1000(void)
{
    uint32_t n = 1000u;
    __asm volatile("1: subs %0, %0, #1\n bne 1b" : "+r"(n)); /* 2000 instructions */
}

static void one_tick(void) { car_fw_step(&fw); }

int main(void)
{
    static const car_fw_config_t config = {
        .brake_timeout = 20000u, .drive_timeout = 50000u, .heartbeat_timeout = 100000u, .boot_time = 50000u,
        .challenge_period = 4000u, .arm_lockout = 250000u, .tick_period = 1000u,
        .tx_period = {1000u, 1000u, 5000u, 5000u, 10000u, 100000u, 1000000u}, .low_battery_raw = 330u,
        .max_delta_counter = 1u, .error_window = 20u, .error_budget = 4u,
        .error_leak_frames = 64u, .error_leak_budget = 8u, .version = {FW_VERSION_MAJOR, FW_VERSION_MINOR, FW_VERSION_PATCH}};
    uint32_t overhead, per_2000, worst = 0u, worst_tick = 0u, burst = 0u, failsafe = 0u, typical = 0u;

    UART_BAUDDIV = 16u;
    UART_CTRL = 1u;
    SYST_RVR = 0xFFFFFFu;
    SYST_CSR = 5u; /* core clock, no interrupt, enabled */
    overhead = counts_of(empty);
    per_2000 = counts_of(loop_1000) - overhead;
    (void)car_fw_init(&fw, &config, 0u, NULL);
    for (uint32_t k = 1u; k <= 400u; k++) {
        uint32_t c;
        now_us = 1000u * k;
        rx_n = rx_i = 0u;
        if (k < 300u) {
            BRAKE();
            if (k % 5u == 0u) DRIVE();
            if (k % 10u == 0u) BEAT();
            if (k == 60u) ARM(fw.token);
            if (k == 200u) {
                while (rx_n < 16u) BRAKE();
            }
        }
        c = counts_of(one_tick) - overhead;
        if (c > worst) { worst = c; worst_tick = k; }
        if (k == 200u) burst = c;
        if (k == 151u) typical = c;
        if (fw.state == CAR_CAR_STATUS_STATE_FAILSAFE_CHOICE && failsafe == 0u) failsafe = c;
    }
    /* instructions = counts * 2000 / per_2000 */
    put("calibration: 2000 instructions = "); put_u32(per_2000); put(" SysTick counts\n");
    put("state "); put_u32(fw.state); put(", frames sent "); put_u32(sent); put("\n");
    put("tick typical (k=151, BRAKE_CMD in, IMU_ACCEL and IMU_GYRO out): "); put_u32((uint32_t)((uint64_t)typical * 2000u / per_2000)); put(" instructions\n");
    put("tick burst (k=200, 16 frames in, every due frame out): "); put_u32((uint32_t)((uint64_t)burst * 2000u / per_2000)); put(" instructions\n");
    put("tick fail-safe (watchdog trip): "); put_u32((uint32_t)((uint64_t)failsafe * 2000u / per_2000)); put(" instructions\n");
    put("tick worst: "); put_u32((uint32_t)((uint64_t)worst * 2000u / per_2000)); put(" instructions at k="); put_u32(worst_tick); put("\n");
    /* semihosting SYS_EXIT, ADP_Stopped_ApplicationExit */
    __asm volatile("mov r0, #0x18\n ldr r1, =0x20026\n bkpt 0xab" ::: "r0", "r1");
    for (;;) {
    }
}

/* ---- start-up ------------------------------------------------------------------------------------------ */
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;

void Reset_Handler(void)
{
    memcpy(&_sdata, &_sidata, (size_t)((char *)&_edata - (char *)&_sdata));
    memset(&_sbss, 0, (size_t)((char *)&_ebss - (char *)&_sbss));
    (void)main();
}

static void Fault_Handler(void)
{
    put("fault\n");
    for (;;) {
    }
}

typedef void (*vector_t)(void);
__attribute__((section(".isr_vector"), used)) static const vector_t vectors[16] = {
    (vector_t)(uintptr_t)&_estack, Reset_Handler, Fault_Handler, Fault_Handler, Fault_Handler, Fault_Handler,
    Fault_Handler};
