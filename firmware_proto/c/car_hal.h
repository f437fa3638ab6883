/**
 * @file car_hal.h
 *
 * @brief The hardware the firmware core (car_fw.h) reaches, and nothing else: a board port implements these.
 *
 * Every function gets the `ctx` pointer given to car_fw_init() (NULL on a board with one car; the host build
 * passes its simulated hardware). Units: time in microseconds of a free-running 32-bit counter (it may wrap:
 * the core extends it to 64 bits, so car_fw_step() must run at least once per 2^32 us = 71 min); every
 * sensor reading and actuator demand in the raw units of its car.dbc signal (car.h documents each signal's
 * scale: accel 0.005 m/s^2, gyro 0.002 rad/s, wheel speed 0.05 rad/s, steer 0.0001 rad, battery 0.02 V,
 * brake duty 0.001, throttle 0.001). The core clamps readings to the DBC range; the port converts its
 * sensor's LSBs to these units (an integer multiply and shift, or float in the port if its FPU allows).
 *
 * What the port must guarantee:
 *  - car_hal_can_receive() pops from a queue that the CAN receive interrupt fills (single producer, single
 *    consumer; the ISR writes the head, the core reads the tail); a full queue drops the newest frame and
 *    the core's E2E check sees the gap as a counter jump or a timeout. It never blocks.
 *  - car_hal_can_send() never blocks: it takes a free TX mailbox or queue slot, or returns false.
 *  - car_hal_brake_pwm() and car_hal_steer_drive() write compare registers only (no waiting).
 *  - car_hal_random16() returns a value that an old rig session cannot predict (a hardware RNG, or an
 *    ADC-noise seeded generator); the core rejects 0 and the current token itself.
 */

#ifndef CAR_HAL_H
#define CAR_HAL_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stdbool.h>
#include <stdint.h>

/** One classic CAN frame. `flags` nonzero (extended ID, remote, error or FD frame) makes it unknown. */
typedef struct {
    uint32_t id;
    uint8_t dlc;
    uint8_t flags;
    uint8_t data[8];
} car_can_frame_t;

#define CAR_CAN_FLAG_EXTENDED (1u)
#define CAR_CAN_FLAG_REMOTE (2u)
#define CAR_CAN_FLAG_ERROR (4u)
#define CAR_CAN_FLAG_FD (8u)

/** Free-running microsecond counter (wraps at 2^32). */
uint32_t car_hal_time_us(void *ctx);

/** Pop the oldest received frame into *frame; false if the receive queue is empty. */
bool car_hal_can_receive(void *ctx, car_can_frame_t *frame);

/** Queue a frame for transmission; false if no TX slot is free (the core counts it). */
bool car_hal_can_send(void *ctx, const car_can_frame_t *frame);

/** Brake PWM duty per wheel (fl, fr, rl, rr), 0..1000 = 0..100 %. */
void car_hal_brake_pwm(void *ctx, const uint16_t duty_permille[4]);

/** Steering servo command (0.0001 rad) and ESC throttle (0.001 of full, signed). */
void car_hal_steer_drive(void *ctx, uint16_t servo_pulse_us, uint16_t esc_pulse_us);

/** IMU specific force (x, y, z, 0.005 m/s^2) and angular rate (x, y, z, 0.002 rad/s), body axes. */
void car_hal_read_imu(void *ctx, int32_t accel_raw[3], int32_t gyro_raw[3]);

/** Wheel angular speeds (fl, fr, rl, rr, 0.05 rad/s, > 0 rolling forward). */
void car_hal_read_wheel_speed(void *ctx, int32_t speed_raw[4]);

/** Measured road-wheel steering angle (0.0001 rad) and battery voltage (0.02 V). */
void car_hal_read_steer_battery(void *ctx, int32_t *steer_raw, int32_t *battery_raw);

/** 16 bits of entropy for the session token. */
uint16_t car_hal_random16(void *ctx);

#ifdef __cplusplus
}
#endif

#endif
