/**
 * @file imu_icm42688.c
 *
 * @brief ICM-42688-P on SPI2, polled (see imu_icm42688.h). SPI2 on APB1 (42 MHz) / 4 = 10.5 MHz, mode 3; the
 * chip allows 24 MHz. A 13-byte burst (address + 12 data) takes about 10 us per tick.
 */

#include "imu_icm42688.h"

#include "board.h"

#define RCC_AHB1ENR REG(0x40023830u)
#define RCC_APB1ENR REG(0x40023840u)
#define GPIOB_BASE 0x40020400u
#define GPIO_MODER(b) REG((b) + 0x00u)
#define GPIO_OSPEEDR(b) REG((b) + 0x08u)
#define GPIO_BSRR(b) REG((b) + 0x18u)
#define GPIO_AFRH(b) REG((b) + 0x24u)
#define SPI2_BASE 0x40003800u
#define SPI_CR1 REG(SPI2_BASE + 0x00u)
#define SPI_SR REG(SPI2_BASE + 0x08u)
#define SPI_DR REG(SPI2_BASE + 0x0Cu)
#define CS_PIN 12u

static bool ok;

static void cs(bool active) { GPIO_BSRR(GPIOB_BASE) = active ? (1u << (CS_PIN + 16u)) : (1u << CS_PIN); }

static uint8_t xfer(uint8_t out)
{
    uint32_t wait = 0u;
    while ((SPI_SR & (1u << 1)) == 0u) { /* TXE */
    }
    SPI_DR = out;
    while ((SPI_SR & 1u) == 0u) { /* RXNE; bounded: a missing clock must not hang the tick */
        if (++wait > 10000u) {
            ok = false;
            return 0u;
        }
    }
    return (uint8_t)SPI_DR;
}

static void write_reg(uint8_t reg, uint8_t value)
{
    cs(true);
    (void)xfer(reg);
    (void)xfer(value);
    cs(false);
}

static void read_regs(uint8_t reg, uint8_t *out, uint32_t n)
{
    cs(true);
    (void)xfer((uint8_t)(reg | ICM42688_SPI_READ));
    for (uint32_t i = 0u; i < n; i++) {
        out[i] = xfer(0u);
    }
    cs(false);
}

static void delay_cycles(uint32_t n)
{
    for (volatile uint32_t i = 0u; i < n; i++) {
    }
}

int32_t imu_scale(int16_t lsb, int32_t k)
{
    int32_t p = (int32_t)lsb * k; /* |p| <= 32768 x 31381 < 2^31 */
    return p >= 0 ? (p + 32768) / 65536 : -((-p + 32768) / 65536);
}

bool imu_init(void)
{
    uint8_t who = 0u;

    RCC_AHB1ENR |= 1u << 1;  /* GPIOB */
    RCC_APB1ENR |= 1u << 14; /* SPI2 */
    GPIO_BSRR(GPIOB_BASE) = 1u << CS_PIN; /* CS high (idle) before it becomes an output */
    GPIO_MODER(GPIOB_BASE) = (GPIO_MODER(GPIOB_BASE) & ~(0xFFu << 24)) | (1u << 24) | (2u << 26) | (2u << 28) |
                             (2u << 30); /* PB12 output, PB13..15 alternate */
    GPIO_OSPEEDR(GPIOB_BASE) |= 0xFFu << 24;
    GPIO_AFRH(GPIOB_BASE) = (GPIO_AFRH(GPIOB_BASE) & ~0xFFF00000u) | (5u << 20) | (5u << 24) | (5u << 28); /* AF5 */
    SPI_CR1 = (1u << 9) | (1u << 8) | (1u << 2) | (1u << 6) | (1u << 3) | 3u; /* SSM, SSI, master, on, /4, mode 3 */
    ok = true;
    write_reg(ICM42688_DEVICE_CONFIG, 1u);
    delay_cycles(200000u); /* > 1 ms at 168 MHz */
    write_reg(ICM42688_REG_BANK_SEL, 0u);
    read_regs(ICM42688_WHO_AM_I, &who, 1u);
    if (!ok || who != ICM42688_WHO_AM_I_VALUE) {
        ok = false;
        return false;
    }
    write_reg(ICM42688_GYRO_CONFIG0, (uint8_t)(ICM42688_GYRO_FS_1000DPS | ICM42688_ODR_1KHZ));
    write_reg(ICM42688_ACCEL_CONFIG0, (uint8_t)(ICM42688_ACCEL_FS_8G | ICM42688_ODR_1KHZ));
    write_reg(ICM42688_PWR_MGMT0, 0x0Fu);
    delay_cycles(50000u); /* 200 us before the first register write after PWR_MGMT0 */
    return ok;
}

bool imu_ok(void) { return ok; }

void imu_poll(void)
{
    uint8_t b[12];
    int16_t v[6];

    if (!ok) {
        return;
    }
    read_regs(ICM42688_ACCEL_DATA_X1, b, 12u);
    for (uint32_t i = 0u; i < 6u; i++) {
        v[i] = (int16_t)(uint16_t)(((uint32_t)b[2u * i] << 8) | b[2u * i + 1u]);
    }
    for (uint32_t i = 0u; i < 3u; i++) {
        board_sensors.accel[i] = imu_scale(v[i], ICM42688_ACCEL_K);
        board_sensors.gyro[i] = imu_scale(v[3u + i], ICM42688_GYRO_K);
    }
}
