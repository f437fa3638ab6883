/**
 * @file port.c
 *
 * @brief An example board port of car_hal.h: STM32F405/407 (Cortex-M4), register level, no vendor HAL.
 *
 * Clocks: HSI 16 MHz -> PLL: core 168 MHz, APB1 42 MHz (its timers 84 MHz), RNG 48 MHz. The clock matters:
 * a tick with 16 received frames and all six sent costs about 16 500 instructions (measured on an emulated
 * Cortex-M4, board/qemu_tick), about 0.1 ms here, but more than the whole 1 ms tick at the reset 16 MHz.
 * Time: TIM2 (32 bit) free-running at 1 MHz. Tick: SysTick at 1 kHz wakes main(), which calls car_fw_step().
 * CAN: bxCAN1 on PB8 (RX) / PB9 (TX), 1 Mbit/s (42 MHz / 3, 1 + 11 + 2 time quanta, sample point 85.7 %),
 * one filter bank accepting every standard ID into FIFO 0 (the core rejects what it does not receive);
 * the FIFO 0 interrupt copies each frame into a single-producer single-consumer ring that
 * car_hal_can_receive() drains (the interrupt writes only the head, the main loop only the tail).
 * Brakes: TIM3 CH1..CH4 (PA6, PA7, PB0, PB1) at 20 kHz, duty 0..1000 per mille. Steering servo and ESC:
 * TIM4 CH1, CH2 (PB6, PB7) at 50 Hz, 1.5 ms +- 0.5 ms pulses. Entropy: the RNG peripheral.
 * Sensors: this port does not drive an IMU or encoders (that is per board); their drivers write the
 * raw readings into `board_sensors` from their own interrupts, and the HAL copies them with interrupts
 * masked so a reading is never torn.
 */

#include <stdint.h>

#include "car_fw.h"

#define REG(addr) (*(volatile uint32_t *)(addr))

#define RCC_BASE 0x40023800u
#define RCC_CR REG(RCC_BASE + 0x00u)
#define RCC_PLLCFGR REG(RCC_BASE + 0x04u)
#define RCC_CFGR REG(RCC_BASE + 0x08u)
#define FLASH_ACR REG(0x40023C00u)
#define RCC_AHB1ENR REG(RCC_BASE + 0x30u)
#define RCC_AHB2ENR REG(RCC_BASE + 0x34u)
#define RCC_APB1ENR REG(RCC_BASE + 0x40u)

#define GPIOA_BASE 0x40020000u
#define GPIOB_BASE 0x40020400u
#define GPIO_MODER(b) REG((b) + 0x00u)
#define GPIO_AFRL(b) REG((b) + 0x20u)
#define GPIO_AFRH(b) REG((b) + 0x24u)

#define TIM2_BASE 0x40000000u
#define TIM3_BASE 0x40000400u
#define TIM4_BASE 0x40000800u
#define TIM_CR1(b) REG((b) + 0x00u)
#define TIM_EGR(b) REG((b) + 0x14u)
#define TIM_CCMR1(b) REG((b) + 0x18u)
#define TIM_CCMR2(b) REG((b) + 0x1Cu)
#define TIM_CCER(b) REG((b) + 0x20u)
#define TIM_CNT(b) REG((b) + 0x24u)
#define TIM_PSC(b) REG((b) + 0x28u)
#define TIM_ARR(b) REG((b) + 0x2Cu)
#define TIM_CCR(b, n) REG((b) + 0x34u + 4u * (n))

#define CAN1_BASE 0x40006400u
#define CAN_MCR REG(CAN1_BASE + 0x000u)
#define CAN_MSR REG(CAN1_BASE + 0x004u)
#define CAN_TSR REG(CAN1_BASE + 0x008u)
#define CAN_RF0R REG(CAN1_BASE + 0x00Cu)
#define CAN_IER REG(CAN1_BASE + 0x014u)
#define CAN_BTR REG(CAN1_BASE + 0x01Cu)
#define CAN_TIR(m) REG(CAN1_BASE + 0x180u + 0x10u * (m))
#define CAN_TDTR(m) REG(CAN1_BASE + 0x184u + 0x10u * (m))
#define CAN_TDLR(m) REG(CAN1_BASE + 0x188u + 0x10u * (m))
#define CAN_TDHR(m) REG(CAN1_BASE + 0x18Cu + 0x10u * (m))
#define CAN_RI0R REG(CAN1_BASE + 0x1B0u)
#define CAN_RDT0R REG(CAN1_BASE + 0x1B4u)
#define CAN_RDL0R REG(CAN1_BASE + 0x1B8u)
#define CAN_RDH0R REG(CAN1_BASE + 0x1BCu)
#define CAN_FMR REG(CAN1_BASE + 0x200u)
#define CAN_FS1R REG(CAN1_BASE + 0x20Cu)
#define CAN_FA1R REG(CAN1_BASE + 0x21Cu)
#define CAN_F0R1 REG(CAN1_BASE + 0x240u)
#define CAN_F0R2 REG(CAN1_BASE + 0x244u)

#define RNG_CR REG(0x50060800u)
#define RNG_SR REG(0x50060804u)
#define RNG_DR REG(0x50060808u)

#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define NVIC_ISER0 REG(0xE000E100u)
#define CAN1_RX0_IRQ 20u

#define CORE_HZ 168000000u
#define APB1_TIMER_HZ 84000000u
#define RX_RING 64u /* power of two; at 1 Mbit/s at most ~16 frames arrive per 1 ms tick */

/* ---- sensors: written by the board's IMU and encoder drivers (not part of this example) ---------------- */
volatile car_fw_sensors_t board_sensors;

/* ---- the CAN receive ring (ISR: producer, main loop: consumer) ---------------------------------------- */
static car_can_frame_t rx_ring[RX_RING];
static volatile uint32_t rx_head; /* written only by the ISR */
static volatile uint32_t rx_tail; /* written only by the main loop */
volatile uint32_t board_rx_dropped;

static volatile uint32_t tick_due;

static inline void dmb(void) { __asm volatile("dmb" ::: "memory"); }
static inline uint32_t irq_save(void)
{
    uint32_t primask;
    __asm volatile("mrs %0, primask\n cpsid i" : "=r"(primask)::"memory");
    return primask;
}
static inline void irq_restore(uint32_t primask) { __asm volatile("msr primask, %0" ::"r"(primask) : "memory"); }

void CAN1_RX0_IRQHandler(void)
{
    while ((CAN_RF0R & 3u) != 0u) { /* FMP0: frames pending in FIFO 0 */
        uint32_t rir = CAN_RI0R, rdtr = CAN_RDT0R, lo = CAN_RDL0R, hi = CAN_RDH0R;
        uint32_t head = rx_head;
        CAN_RF0R = 1u << 5; /* RFOM0: release the FIFO slot */
        if (head - rx_tail >= RX_RING) {
            board_rx_dropped++;
            continue;
        }
        car_can_frame_t *f = &rx_ring[head % RX_RING];
        f->flags = (uint8_t)(((rir & 4u) != 0u ? CAR_CAN_FLAG_EXTENDED : 0u) |
                             ((rir & 2u) != 0u ? CAR_CAN_FLAG_REMOTE : 0u));
        f->id = (rir & 4u) != 0u ? (rir >> 3) : (rir >> 21);
        f->dlc = (uint8_t)(rdtr & 0xFu);
        for (uint32_t i = 0u; i < 4u; i++) {
            f->data[i] = (uint8_t)(lo >> (8u * i));
            f->data[4u + i] = (uint8_t)(hi >> (8u * i));
        }
        dmb(); /* the slot is written before the head says so */
        rx_head = head + 1u;
    }
}

void SysTick_Handler(void) { tick_due = 1u; }

/* ---- car_hal.h ----------------------------------------------------------------------------------------- */

uint32_t car_hal_time_us(void *ctx)
{
    (void)ctx;
    return TIM_CNT(TIM2_BASE);
}

bool car_hal_can_receive(void *ctx, car_can_frame_t *frame)
{
    uint32_t tail = rx_tail;
    (void)ctx;
    if (tail == rx_head) {
        return false;
    }
    dmb();
    *frame = rx_ring[tail % RX_RING];
    dmb(); /* the slot is read before it is handed back */
    rx_tail = tail + 1u;
    return true;
}

bool car_hal_can_send(void *ctx, const car_can_frame_t *frame)
{
    uint32_t tsr = CAN_TSR;
    uint32_t m;
    (void)ctx;
    if ((tsr & (7u << 26)) == 0u) { /* TME0..2: no empty mailbox */
        return false;
    }
    m = (tsr >> 24) & 3u; /* CODE: the next empty mailbox */
    CAN_TDTR(m) = frame->dlc;
    CAN_TDLR(m) = (uint32_t)frame->data[0] | ((uint32_t)frame->data[1] << 8) | ((uint32_t)frame->data[2] << 16) |
                  ((uint32_t)frame->data[3] << 24);
    CAN_TDHR(m) = (uint32_t)frame->data[4] | ((uint32_t)frame->data[5] << 8) | ((uint32_t)frame->data[6] << 16) |
                  ((uint32_t)frame->data[7] << 24);
    CAN_TIR(m) = (frame->id << 21) | 1u; /* standard ID, TXRQ */
    return true;
}

#define BRAKE_ARR (APB1_TIMER_HZ / 20000u - 1u) /* 20 kHz, 4200 counts */
#define SERVO_PSC (APB1_TIMER_HZ / 1000000u - 1u) /* 1 MHz */
#define SERVO_ARR (20000u - 1u)           /* 50 Hz */

void car_hal_brake_pwm(void *ctx, const uint16_t duty_permille[4])
{
    (void)ctx;
    for (uint32_t i = 0u; i < 4u; i++) {
        uint32_t duty = duty_permille[i] > 1000u ? 1000u : duty_permille[i];
        TIM_CCR(TIM3_BASE, i) = duty * (BRAKE_ARR + 1u) / 1000u;
    }
}

static uint32_t servo_pulse_us(int32_t value, int32_t full) /* -full..full -> 1000..2000 us */
{
    int32_t v = value < -full ? -full : (value > full ? full : value);
    return (uint32_t)(1500 + v * 500 / full);
}

void car_hal_steer_drive(void *ctx, int16_t steer_raw, int16_t throttle_raw)
{
    (void)ctx;
    TIM_CCR(TIM4_BASE, 0u) = servo_pulse_us(steer_raw, 15000); /* +-1.5 rad at full travel: calibrate per car */
    TIM_CCR(TIM4_BASE, 1u) = servo_pulse_us(throttle_raw, 1000);
}

void car_hal_read_imu(void *ctx, int32_t accel_raw[3], int32_t gyro_raw[3])
{
    uint32_t primask = irq_save();
    (void)ctx;
    for (uint32_t i = 0u; i < 3u; i++) {
        accel_raw[i] = board_sensors.accel[i];
        gyro_raw[i] = board_sensors.gyro[i];
    }
    irq_restore(primask);
}

void car_hal_read_wheel_speed(void *ctx, int32_t speed_raw[4])
{
    uint32_t primask = irq_save();
    (void)ctx;
    for (uint32_t i = 0u; i < 4u; i++) {
        speed_raw[i] = board_sensors.wheel_speed[i];
    }
    irq_restore(primask);
}

void car_hal_read_steer_battery(void *ctx, int32_t *steer_raw, int32_t *battery_raw)
{
    uint32_t primask = irq_save();
    (void)ctx;
    *steer_raw = board_sensors.steer;
    *battery_raw = board_sensors.battery;
    irq_restore(primask);
}

uint16_t car_hal_random16(void *ctx)
{
    (void)ctx;
    while ((RNG_SR & 1u) == 0u) { /* DRDY: a new 32-bit value every 40 RNG clocks (< 1 us) */
    }
    return (uint16_t)RNG_DR;
}

/* ---- set-up and the main loop -------------------------------------------------------------------------- */

static void gpio_af(uint32_t base, uint32_t pin, uint32_t af)
{
    GPIO_MODER(base) = (GPIO_MODER(base) & ~(3u << (2u * pin))) | (2u << (2u * pin));
    if (pin < 8u) {
        GPIO_AFRL(base) = (GPIO_AFRL(base) & ~(0xFu << (4u * pin))) | (af << (4u * pin));
    } else {
        GPIO_AFRH(base) = (GPIO_AFRH(base) & ~(0xFu << (4u * (pin - 8u)))) | (af << (4u * (pin - 8u)));
    }
}

static void board_init(void)
{
    /* PLL from HSI: 16 MHz / 8 * 168 = 336 MHz VCO, / 2 = 168 MHz core (PLLP), / 7 = 48 MHz RNG (PLLQ) */
    RCC_PLLCFGR = 8u | (168u << 6) | (0u << 16) | (7u << 24);
    RCC_CR |= 1u << 24;
    while ((RCC_CR & (1u << 25)) == 0u) {
    }
    FLASH_ACR = 5u | (7u << 8);                       /* 5 wait states at 168 MHz, caches and prefetch */
    RCC_CFGR = (5u << 10) | (4u << 13) | 2u;          /* APB1 / 4 = 42 MHz, APB2 / 2 = 84 MHz, SYSCLK = PLL */
    while ((RCC_CFGR & (3u << 2)) != (2u << 2)) {
    }
    RCC_AHB1ENR |= 3u;        /* GPIOA, GPIOB */
    RCC_AHB2ENR |= 1u << 6;   /* RNG */
    RCC_APB1ENR |= 7u | (1u << 25); /* TIM2, TIM3, TIM4, CAN1 */
    RNG_CR = 1u << 2;

    TIM_PSC(TIM2_BASE) = APB1_TIMER_HZ / 1000000u - 1u; /* 1 MHz, 32-bit free-running */
    TIM_ARR(TIM2_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM2_BASE) = 1u;
    TIM_CR1(TIM2_BASE) = 1u;

    gpio_af(GPIOA_BASE, 6u, 2u);
    gpio_af(GPIOA_BASE, 7u, 2u);
    gpio_af(GPIOB_BASE, 0u, 2u);
    gpio_af(GPIOB_BASE, 1u, 2u);
    TIM_ARR(TIM3_BASE) = BRAKE_ARR;
    TIM_CCMR1(TIM3_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11); /* PWM mode 1, preload */
    TIM_CCMR2(TIM3_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11);
    TIM_CCER(TIM3_BASE) = 0x1111u;
    TIM_EGR(TIM3_BASE) = 1u;
    TIM_CR1(TIM3_BASE) = (1u << 7) | 1u;

    gpio_af(GPIOB_BASE, 6u, 2u);
    gpio_af(GPIOB_BASE, 7u, 2u);
    TIM_PSC(TIM4_BASE) = SERVO_PSC;
    TIM_ARR(TIM4_BASE) = SERVO_ARR;
    TIM_CCMR1(TIM4_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11);
    TIM_CCER(TIM4_BASE) = 0x11u;
    TIM_CCR(TIM4_BASE, 0u) = 1500u;
    TIM_CCR(TIM4_BASE, 1u) = 1500u;
    TIM_EGR(TIM4_BASE) = 1u;
    TIM_CR1(TIM4_BASE) = (1u << 7) | 1u;

    gpio_af(GPIOB_BASE, 8u, 9u);
    gpio_af(GPIOB_BASE, 9u, 9u);
    CAN_MCR = 1u; /* INRQ: initialisation mode */
    while ((CAN_MSR & 1u) == 0u) {
    }
    CAN_BTR = (1u << 20) | (10u << 16) | 2u; /* TS2 = 2 tq, TS1 = 11 tq, BRP = 3, SJW = 1 */
    CAN_FMR |= 1u;                            /* filter init */
    CAN_FS1R |= 1u;
    CAN_F0R1 = 0u;
    CAN_F0R2 = 0u; /* mask 0: every ID */
    CAN_FA1R |= 1u;
    CAN_FMR &= ~1u;
    CAN_IER = 1u << 1;           /* FMPIE0 */
    CAN_MCR = (1u << 6) | (1u << 2); /* leave init; ABOM: automatic bus-off recovery; TXFP: send in request order */
    while ((CAN_MSR & 1u) != 0u) {
    }
    NVIC_ISER0 = 1u << CAN1_RX0_IRQ;

    SYST_RVR = CORE_HZ / 1000u - 1u;
    SYST_CVR = 0u;
    SYST_CSR = 7u; /* core clock, interrupt, enable */
}

static car_fw_t fw;

static const car_fw_config_t config = {
    .brake_timeout = 20000u, .drive_timeout = 50000u, .heartbeat_timeout = 100000u, .boot_time = 50000u,
    .challenge_period = 4000u, .arm_lockout = 250000u, .tick_period = 1000u,
    .tx_period = {1000u * CAR_IMU_ACCEL_CYCLE_TIME_MS, 1000u * CAR_IMU_GYRO_CYCLE_TIME_MS,
                  1000u * CAR_WHEEL_SPEED_CYCLE_TIME_MS, 1000u * CAR_STEER_MEAS_CYCLE_TIME_MS,
                  1000u * CAR_CAR_STATUS_CYCLE_TIME_MS, 1000u * CAR_CAR_DIAG_CYCLE_TIME_MS},
    .low_battery_raw = 330u, /* 6.6 V in 0.02 V */
    .max_delta_counter = 1u, .error_window = 20u, .error_budget = 4u,
    .error_leak_frames = 64u, .error_leak_budget = 8u, .version = {0u, 1u, 0u}};

int main(void)
{
    board_init();
    if (car_fw_init(&fw, &config, car_hal_time_us(NULL), NULL) != 0) {
        for (;;) { /* a bad config never runs: brakes stay released (PWM compare 0) */
        }
    }
    for (;;) {
        while (tick_due == 0u) {
            __asm volatile("wfi");
        }
        tick_due = 0u;
        car_fw_step(&fw);
    }
}
