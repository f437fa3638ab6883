/**
 * @file imu_icm42688.h
 *
 * @brief Example IMU driver: TDK InvenSense ICM-42688-P on SPI2 (PB13 SCK, PB14 MISO, PB15 MOSI, PB12 CS).
 *
 * imu_init() resets the chip, checks WHO_AM_I (0x47), sets accel +-8 g and gyro +-1000 dps at 1 kHz in low-noise
 * mode; imu_poll() (once per tick, main loop) burst-reads the 12 data bytes and writes board_sensors.accel and
 * .gyro in the DBC's raw units. A chip that does not answer leaves the readings at 0 and imu_ok() false.
 */

#ifndef IMU_ICM42688_H
#define IMU_ICM42688_H

#include <stdbool.h>
#include <stdint.h>

/* Register map (bank 0), datasheet DS-000347 rev 1.7, section 14. */
#define ICM42688_DEVICE_CONFIG (0x11u) /* bit 0: soft reset (then wait 1 ms) */
#define ICM42688_INT_CONFIG (0x14u)
#define ICM42688_TEMP_DATA1 (0x1Du)
#define ICM42688_ACCEL_DATA_X1 (0x1Fu) /* 0x1F..0x24 accel X, Y, Z; 0x25..0x2A gyro X, Y, Z; big-endian int16 */
#define ICM42688_GYRO_DATA_X1 (0x25u)
#define ICM42688_INT_STATUS (0x2Du)
#define ICM42688_PWR_MGMT0 (0x4Eu)     /* 0x0F: gyro and accel in low-noise mode */
#define ICM42688_GYRO_CONFIG0 (0x4Fu)  /* [7:5] full scale, [3:0] ODR */
#define ICM42688_ACCEL_CONFIG0 (0x50u) /* [7:5] full scale, [3:0] ODR */
#define ICM42688_WHO_AM_I (0x75u)
#define ICM42688_REG_BANK_SEL (0x76u)
#define ICM42688_WHO_AM_I_VALUE (0x47u)
#define ICM42688_SPI_READ (0x80u)      /* address bit 7 set: read */
#define ICM42688_ODR_1KHZ (0x06u)
#define ICM42688_GYRO_FS_1000DPS (1u << 5)
#define ICM42688_ACCEL_FS_8G (1u << 5)

/* LSB to DBC raw, as (lsb x K) / 65536:
 *  accel +-8 g: 4096 LSB/g; raw unit 0.005 m/s^2: 9.80665 / (4096 x 0.005) = 0.478840 -> K = 31381
 *  gyro +-1000 dps: 32.8 LSB/(deg/s); raw unit 0.002 rad/s: (pi / 180) / (32.8 x 0.002) = 0.266053 -> K = 17436
 * Body axes: this mounting has the chip's X forward, Y left, Z up (as the car's body frame); a board mounted
 * otherwise permutes and negates axes in imu_poll(). */
#define ICM42688_ACCEL_K (31381)
#define ICM42688_GYRO_K (17436)

bool imu_init(void);
void imu_poll(void);
bool imu_ok(void);

/** (lsb x k) / 65536, rounded half away from zero: the conversion imu_poll applies. */
int32_t imu_scale(int16_t lsb, int32_t k);

#endif
