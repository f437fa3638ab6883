/**
 * @file wheel_encoder.c
 *
 * @brief Wheel speeds from TIM5's input captures (see wheel_encoder.h).
 */

#include "wheel_encoder.h"

#include "board.h"

#define RCC_AHB1ENR REG(0x40023830u)
#define RCC_APB1ENR REG(0x40023840u)
#define GPIOA_BASE 0x40020000u
#define GPIO_MODER(b) REG((b) + 0x00u)
#define GPIO_PUPDR(b) REG((b) + 0x0Cu)
#define GPIO_AFRL(b) REG((b) + 0x20u)
#define TIM5_BASE 0x40000C00u
#define TIM_CR1 REG(TIM5_BASE + 0x00u)
#define TIM_DIER REG(TIM5_BASE + 0x0Cu)
#define TIM_SR REG(TIM5_BASE + 0x10u)
#define TIM_EGR REG(TIM5_BASE + 0x14u)
#define TIM_CCMR1 REG(TIM5_BASE + 0x18u)
#define TIM_CCMR2 REG(TIM5_BASE + 0x1Cu)
#define TIM_CCER REG(TIM5_BASE + 0x20u)
#define TIM_CNT REG(TIM5_BASE + 0x24u)
#define TIM_PSC REG(TIM5_BASE + 0x28u)
#define TIM_ARR REG(TIM5_BASE + 0x2Cu)
#define TIM_CCR(n) REG(TIM5_BASE + 0x34u + 4u * (n))
#define NVIC_ISER1 REG(0xE000E104u)
#define TIM5_IRQ 50u
#define APB1_TIMER_HZ 84000000u

static volatile uint32_t last_edge[4]; /* TIM5 count (us) of each wheel's latest edge */
static volatile uint32_t period[4];    /* us between its latest two edges, 0 = none yet */
static volatile uint8_t seen[4];

void TIM5_IRQHandler(void)
{
    uint32_t sr = TIM_SR;

    TIM_SR = ~(sr & 0x1Eu); /* clear the CCxIF flags seen (rc_w0) */
    for (uint32_t ch = 0u; ch < 4u; ch++) {
        if ((sr & (1u << (ch + 1u))) != 0u) {
            uint32_t t = TIM_CCR(ch);
            if (seen[ch] != 0u) {
                period[ch] = t - last_edge[ch]; /* 32-bit counter: wrap-safe difference */
            }
            last_edge[ch] = t;
            seen[ch] = 1u;
        }
    }
}

int32_t wheel_encoder_raw(uint32_t period_us)
{
    uint32_t raw;

    if (period_us == 0u) {
        return 0;
    }
    raw = (WHEEL_RAW_US + period_us / 2u) / period_us;
    return raw > (uint32_t)WHEEL_RAW_MAX ? WHEEL_RAW_MAX : (int32_t)raw;
}

void wheel_encoder_init(void)
{
    RCC_AHB1ENR |= 1u;      /* GPIOA */
    RCC_APB1ENR |= 1u << 3; /* TIM5 */
    GPIO_MODER(GPIOA_BASE) = (GPIO_MODER(GPIOA_BASE) & ~0xFFu) | 0xAAu; /* PA0..PA3 alternate */
    GPIO_PUPDR(GPIOA_BASE) = (GPIO_PUPDR(GPIOA_BASE) & ~0xFFu) | 0x55u; /* pull-ups (open-collector Hall) */
    GPIO_AFRL(GPIOA_BASE) = (GPIO_AFRL(GPIOA_BASE) & ~0xFFFFu) | 0x2222u; /* AF2: TIM5 CH1..CH4 */
    TIM_PSC = APB1_TIMER_HZ / 1000000u - 1u;
    TIM_ARR = 0xFFFFFFFFu;
    TIM_CCMR1 = 1u | (3u << 4) | (1u << 8) | (3u << 12); /* CC1S, CC2S = TI1, TI2; filter 8 samples */
    TIM_CCMR2 = 1u | (3u << 4) | (1u << 8) | (3u << 12);
    TIM_CCER = 0x1111u; /* capture on rising edges */
    TIM_DIER = 0x1Eu;   /* CC1IE..CC4IE */
    TIM_EGR = 1u;
    TIM_CR1 = 1u;
    NVIC_ISER1 = 1u << (TIM5_IRQ - 32u);
}

void wheel_encoder_poll(void)
{
    uint32_t now = TIM_CNT; /* the captures' own 1 MHz clock */

    for (uint32_t ch = 0u; ch < 4u; ch++) {
        uint32_t primask;
        uint32_t p;
        uint32_t edge;
        __asm volatile("mrs %0, primask\n cpsid i" : "=r"(primask)::"memory");
        p = period[ch];
        edge = last_edge[ch];
        __asm volatile("msr primask, %0" ::"r"(primask) : "memory");
        board_sensors.wheel_speed[ch] = (now - edge > WHEEL_STOP_US || p > WHEEL_STOP_US) ? 0 : wheel_encoder_raw(p);
    }
}
