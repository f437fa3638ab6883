/**
 * @file port.c
 *
 * @brief An example board port of car_hal.h: STM32F405/407 (Cortex-M4), register level, no vendor HAL.
 *
 * Clocks: HSE 8 MHz crystal -> PLL: core 168 MHz, APB1 42 MHz (its timers 84 MHz), RNG 48 MHz; the clock
 * security system is on (an HSE failure raises the NMI: fail-safe, then the IWDG resets). CAN's bit timing
 * needs the crystal: see the oscillator tolerance check below. The clock matters for time too: a tick with
 * 16 received frames and all six sent costs about 16 500 instructions (measured on an emulated Cortex-M4,
 * board/qemu_tick), about 0.1 ms here, but more than the whole 1 ms tick at the reset 16 MHz.
 * Time: TIM2 (32 bit) free-running at 1 MHz. Tick: SysTick at 1 kHz wakes main(), which polls the IMU, the
 * encoders' timeouts, then calls car_fw_step() and, if the tick finished in time, refreshes the IWDG.
 * CAN: bxCAN1 on PB8 (RX) / PB9 (TX), 1 Mbit/s (42 MHz / 3, 1 + 11 + 2 time quanta, sample point 85.7 %),
 * one filter bank accepting every standard ID into FIFO 0 (the core rejects what it does not receive);
 * the FIFO 0 interrupt copies each frame into a single-producer single-consumer ring that
 * car_hal_can_receive() drains (the interrupt writes only the head, the main loop only the tail).
 * Brakes: TIM3 CH1..CH4 (PA6, PA7, PB0, PB1) at 20 kHz, duty 0..1000 per mille. Steering servo and ESC:
 * TIM4 CH1, CH2 (PB6, PB7) at 50 Hz, the pulses the core computes from its settings (servo map, ESC travel).
 * Entropy: the RNG peripheral.
 * Sensors: an ICM-42688-P IMU on SPI2 (imu_icm42688.c) and four wheel encoders on TIM5's input captures
 * (wheel_encoder.c), both run from the main loop, so `board_sensors` is written and read in one context.
 *
 * Safe state (README.md, "Safety model"): brakes released (compare 0, pins low), ESC neutral and servo
 * centred (1.5 ms pulses). board_safe_outputs() sets it at reset (before anything else), on a bad
 * configuration, on a clock failure, in every fault handler (startup.c) and whenever the core is not ARMED;
 * the independent watchdog (IWDG, LSI clock) resets the chip when the healthy tick stops refreshing it.
 */

#include <stdint.h>

#include "board.h"
#include "car_fw.h"
#include "fw_ident.h"
#include "imu_icm42688.h"
#include "wheel_encoder.h"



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

#define IWDG_KR REG(0x40003000u)
#define IWDG_PR REG(0x40003004u)
#define IWDG_RLR REG(0x40003008u)
#define IWDG_SR REG(0x4000300Cu)
#define DBGMCU_APB1_FZ REG(0xE0042008u)

#define GPIO_ODR(b) REG((b) + 0x14u)
#define GPIO_BSRR(b) REG((b) + 0x18u)

#define HSE_HZ 8000000u
#define CORE_HZ 168000000u
#define APB1_HZ 42000000u
#define APB1_TIMER_HZ 84000000u
#define RX_RING 64u /* power of two; at 1 Mbit/s at most ~16 frames arrive per 1 ms tick */

/* ---- CAN bit timing and its oscillator tolerance, checked at build time --------------------------------
 * Bit rate = APB1 / (BRP x NBT), NBT = 1 (sync) + TS1 + TS2 time quanta. Each node's clock may deviate from
 * nominal by at most df (Bosch CAN 2.0; ISO 11898-1), the smaller of
 *     df1 = SJW / (2 x 10 x NBT)                         (resynchronisation over 10 bits without an edge)
 *     df2 = min(PS1, PS2) / (2 x (13 x NBT - PS2))       (the 13 bits from SOF to an error flag's edge)
 * with PS1 <= TS1 (bxCAN's TS1 holds the propagation segment too: PS2 is the smaller here). For BRP 3,
 * TS1 11, TS2 2, SJW 1: df1 = 1 / 280 = 3571 ppm, df2 = 2 / 360 = 5556 ppm, df = 0.357 %. The HSI RC
 * oscillator is trimmed to +-1 % (10 000 ppm) at 25 C: it fails this; an HSE crystal (+-50 ppm, with aging
 * and temperature within CAN_CLOCK_TOLERANCE_PPM) passes with a wide margin. The rig's CAN adapter must meet
 * the same df. */
#define CAN_BRP 3u
#define CAN_TS1 11u
#define CAN_TS2 2u
#define CAN_SJW 1u
#define CAN_NBT (1u + CAN_TS1 + CAN_TS2)
#define CAN_BITRATE 1000000u
#define CAN_CLOCK_TOLERANCE_PPM 100u /* HSE crystal: initial + temperature + aging, with margin */
#define CAN_MIN_PS (CAN_TS1 < CAN_TS2 ? CAN_TS1 : CAN_TS2)
#define CAN_DF1_PPM (CAN_SJW * 1000000u / (20u * CAN_NBT))
#define CAN_DF2_PPM (CAN_MIN_PS * 1000000u / (2u * (13u * CAN_NBT - CAN_TS2)))
#define CAN_DF_PPM (CAN_DF1_PPM < CAN_DF2_PPM ? CAN_DF1_PPM : CAN_DF2_PPM)
#if APB1_HZ / (CAN_BRP * CAN_NBT) != CAN_BITRATE || APB1_HZ % (CAN_BRP * CAN_NBT) != 0u
#error "CAN bit timing: APB1 / (BRP x NBT) is not the bit rate"
#endif
#if CAN_CLOCK_TOLERANCE_PPM > CAN_DF_PPM
#error "CAN bit timing: the clock's tolerance exceeds what the bit timing tolerates (df, above)"
#endif
#if CAN_SJW > CAN_TS2 || CAN_SJW > 4u || CAN_TS1 > 16u || CAN_TS2 > 8u
#error "CAN bit timing: SJW <= TS2, SJW <= 4, TS1 <= 16, TS2 <= 8 on bxCAN"
#endif

/* ---- sensors: written by the IMU and encoder drivers, from the main loop ------------------------------- */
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
#define SERVO_NEUTRAL_US 1500u

/* The safe state, from any context (reset, fault handlers, NMI): a few stores, no stack beyond a frame, no
 * clock assumption. Brake pins are forced to GPIO outputs driven low (released even if TIM3 is stopped or
 * misconfigured), the compares to 0; TIM4 keeps running with 1.5 ms pulses (ESC neutral, servo centred) when
 * its clock is on, and its pins otherwise stay inputs (no pulse: the ESC's own signal-loss neutral). */
static void safe_compares(void)
{
    if ((RCC_APB1ENR & (1u << 1)) != 0u) { /* TIM3 clocked: its registers are writable */
        for (uint32_t i = 0u; i < 4u; i++) {
            TIM_CCR(TIM3_BASE, i) = 0u;
        }
    }
    if ((RCC_APB1ENR & (1u << 2)) != 0u) { /* TIM4 */
        TIM_CCR(TIM4_BASE, 0u) = SERVO_NEUTRAL_US;
        TIM_CCR(TIM4_BASE, 1u) = SERVO_NEUTRAL_US;
    }
}

void board_safe_outputs(void)
{
    const uint32_t brake_pins_a = (1u << 6) | (1u << 7); /* PA6, PA7 */
    const uint32_t brake_pins_b = (1u << 0) | (1u << 1); /* PB0, PB1 */

    RCC_AHB1ENR |= 3u; /* GPIOA, GPIOB clocks (harmless if on) */
    GPIO_BSRR(GPIOA_BASE) = brake_pins_a << 16; /* low */
    GPIO_BSRR(GPIOB_BASE) = brake_pins_b << 16;
    GPIO_MODER(GPIOA_BASE) = (GPIO_MODER(GPIOA_BASE) & ~((3u << 12) | (3u << 14))) | (1u << 12) | (1u << 14);
    GPIO_MODER(GPIOB_BASE) = (GPIO_MODER(GPIOB_BASE) & ~((3u << 0) | (3u << 2))) | (1u << 0) | (1u << 2);
    safe_compares();
}

/* Every fault handler ends here (startup.c): outputs safe, then no refresh until the IWDG resets the chip. */
void board_fault(void)
{
    board_safe_outputs();
    for (;;) {
    }
}

void car_hal_brake_pwm(void *ctx, const uint16_t duty_permille[4])
{
    (void)ctx;
    for (uint32_t i = 0u; i < 4u; i++) {
        uint32_t duty = duty_permille[i] > 1000u ? 1000u : duty_permille[i];
        TIM_CCR(TIM3_BASE, i) = duty * (BRAKE_ARR + 1u) / 1000u;
    }
}

/* The pulses come from the core (car_fw_demand_t): the servo's through the settings' servo map (road-wheel angle
 * to command, with its lock), the ESC's through its travel; both bounded by car_fw_config_check. */
void car_hal_steer_drive(void *ctx, uint16_t servo_pulse_us, uint16_t esc_pulse_us)
{
    (void)ctx;
    TIM_CCR(TIM4_BASE, 0u) = servo_pulse_us; /* TIM4 counts microseconds (SERVO_ARR: 20 ms) */
    TIM_CCR(TIM4_BASE, 1u) = esc_pulse_us;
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

static bool clock_init(void)
{
    uint32_t wait = 0u;

    RCC_CR |= 1u << 16; /* HSEON */
    while ((RCC_CR & (1u << 17)) == 0u) { /* HSERDY: a crystal starts in about 2 ms */
        if (++wait > 2000000u) {
            return false; /* no crystal: never run CAN from the HSI (see the tolerance check) */
        }
    }
    /* PLL from HSE: 8 MHz / 8 * 336 = 336 MHz VCO, / 2 = 168 MHz core (PLLP), / 7 = 48 MHz RNG (PLLQ) */
    RCC_PLLCFGR = (HSE_HZ / 1000000u) | (336u << 6) | (0u << 16) | (1u << 22) | (7u << 24); /* PLLSRC = HSE */
    RCC_CR |= (1u << 24) | (1u << 19); /* PLLON, CSSON: an HSE failure raises the NMI */
    while ((RCC_CR & (1u << 25)) == 0u) {
    }
    FLASH_ACR = 5u | (7u << 8);                       /* 5 wait states at 168 MHz, caches and prefetch */
    RCC_CFGR = (5u << 10) | (4u << 13) | 2u;          /* APB1 / 4 = 42 MHz, APB2 / 2 = 84 MHz, SYSCLK = PLL */
    while ((RCC_CFGR & (3u << 2)) != (2u << 2)) {
    }
    return true;
}

/* The independent watchdog: LSI (17..47 kHz, 32 kHz nominal) / 32, reload 63: a reset 43..118 ms (63 ms
 * nominal) after the last refresh; stopped while a debugger halts the core. Once started it cannot be
 * stopped. */
static void iwdg_start(void)
{
    DBGMCU_APB1_FZ |= 1u << 12; /* DBG_IWDG_STOP */
    IWDG_KR = 0xCCCCu;          /* start (also starts the LSI) */
    IWDG_KR = 0x5555u;          /* unlock PR and RLR */
    IWDG_PR = 3u;               /* / 32 */
    IWDG_RLR = 63u;
    while ((IWDG_SR & 3u) != 0u) { /* PVU, RVU: the values reached the LSI domain */
    }
    IWDG_KR = 0xAAAAu;
}

static void iwdg_refresh(void) { IWDG_KR = 0xAAAAu; }

/* Hand the brake pins back to TIM3 (after board_init's timer set-up, compares 0). */
static void brake_pins_to_timer(void)
{
    gpio_af(GPIOA_BASE, 6u, 2u);
    gpio_af(GPIOA_BASE, 7u, 2u);
    gpio_af(GPIOB_BASE, 0u, 2u);
    gpio_af(GPIOB_BASE, 1u, 2u);
}

static void board_init(void)
{
    RCC_AHB1ENR |= 3u;        /* GPIOA, GPIOB */
    RCC_AHB2ENR |= 1u << 6;   /* RNG */
    RCC_APB1ENR |= 7u | (1u << 25); /* TIM2, TIM3, TIM4, CAN1 */
    RNG_CR = 1u << 2;

    TIM_PSC(TIM2_BASE) = APB1_TIMER_HZ / 1000000u - 1u; /* 1 MHz, 32-bit free-running */
    TIM_ARR(TIM2_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM2_BASE) = 1u;
    TIM_CR1(TIM2_BASE) = 1u;

    TIM_ARR(TIM3_BASE) = BRAKE_ARR;
    TIM_CCMR1(TIM3_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11); /* PWM mode 1, preload */
    TIM_CCMR2(TIM3_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11);
    TIM_CCER(TIM3_BASE) = 0x1111u;
    TIM_EGR(TIM3_BASE) = 1u;
    TIM_CR1(TIM3_BASE) = (1u << 7) | 1u; /* compares 0: the pins go to the timer released */
    brake_pins_to_timer();

    gpio_af(GPIOB_BASE, 6u, 2u);
    gpio_af(GPIOB_BASE, 7u, 2u);
    TIM_PSC(TIM4_BASE) = SERVO_PSC;
    TIM_ARR(TIM4_BASE) = SERVO_ARR;
    TIM_CCMR1(TIM4_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11);
    TIM_CCER(TIM4_BASE) = 0x11u;
    TIM_CCR(TIM4_BASE, 0u) = SERVO_NEUTRAL_US;
    TIM_CCR(TIM4_BASE, 1u) = SERVO_NEUTRAL_US;
    TIM_EGR(TIM4_BASE) = 1u;
    TIM_CR1(TIM4_BASE) = (1u << 7) | 1u;

    gpio_af(GPIOB_BASE, 8u, 9u);
    gpio_af(GPIOB_BASE, 9u, 9u);
    CAN_MCR = 1u; /* INRQ: initialisation mode */
    while ((CAN_MSR & 1u) == 0u) {
    }
    CAN_BTR = ((CAN_SJW - 1u) << 24) | ((CAN_TS2 - 1u) << 20) | ((CAN_TS1 - 1u) << 16) | (CAN_BRP - 1u);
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

    imu_init();
    wheel_encoder_init();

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
                  1000u * CAR_CAR_STATUS_CYCLE_TIME_MS, 1000u * CAR_CAR_DIAG_CYCLE_TIME_MS,
                  1000u * CAR_FW_IDENT_CYCLE_TIME_MS},
    .low_battery_raw = 330u, /* 6.6 V in 0.02 V */
    .max_delta_counter = 1u, .error_window = 20u, .error_budget = 4u,
    .error_leak_frames = 64u, .error_leak_budget = 8u,
    .version = {FW_VERSION_MAJOR, FW_VERSION_MINOR, FW_VERSION_PATCH}, /* fw_ident.h, from firmware_proto/c/VERSION */
    .source_hash = FW_SOURCE_HASH,
    /* the steering servo's map and the pulses (FirmwareConfig's defaults, the scale10 car: a linear map to the
     * 0.6 rad lock): calibrate per car from its car file's [steering] map (docs/firmware.md) */
    .servo_angle_raw = {-6000, 0, 6000}, .servo_command = {-1000, 0, 1000}, .servo_points = 3u,
    .servo_neutral_us = 1500u, .servo_travel_us = 500u, .esc_neutral_us = 1500u, .esc_travel_us = 500u};

/* Build identity, readable by a debugger or `strings` in the image: version and the source hash. */
__attribute__((used, section(".fw_ident"))) const char board_fw_ident[] = FW_IDENT_STRING;

int main(void)
{
    board_safe_outputs();
    if (!clock_init()) {
        board_fault(); /* no IWDG yet: parks with the outputs safe, on the HSI */
    }
    board_init();
    if (car_fw_init(&fw, &config, car_hal_time_us(NULL), NULL) != 0) {
        board_fault(); /* a bad configuration never runs */
    }
    iwdg_start();
    for (;;) {
        while (tick_due == 0u) {
            __asm volatile("wfi");
        }
        tick_due = 0u;
        imu_poll();
        wheel_encoder_poll();
        car_fw_step(&fw);
        if (car_fw_state(&fw) != CAR_CAR_STATUS_STATE_ARMED_CHOICE) {
            safe_compares(); /* belt and braces: the core's demand is already 0 / neutral */
        }
        if (tick_due == 0u) { /* the healthy path: the tick finished before the next one was due */
            iwdg_refresh();
        }
    }
}
