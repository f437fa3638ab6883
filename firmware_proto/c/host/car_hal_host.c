/**
 * @file car_hal_host.c
 *
 * @brief car_hal.h on the host: simulated hardware that firmware_proto/cfirmware.py (ctypes) drives.
 *
 * One car_host_t per firmware instance (the `hal` context of car_fw_init): the clock, a receive queue,
 * a transmit queue, the latest PWM and servo outputs, sensor readings, and a pool of random numbers that
 * Python fills (so a seeded run draws the same session tokens and challenges as the Python reference; unseeded,
 * Python fills it from the OS's source), and the OS's source (/dev/urandom) when that pool runs dry.
 */

#include <stdio.h>
#include <string.h>

#include "car_fw.h"

#define HOST_QUEUE (256u)
#define HOST_RANDOM (256u)

typedef struct {
    uint32_t time_us;
    car_can_frame_t rx[HOST_QUEUE];
    uint32_t rx_head, rx_tail;
    car_can_frame_t tx[HOST_QUEUE];
    uint32_t tx_head, tx_tail;
    uint16_t brake[4];
    uint16_t servo_us, esc_us; /* the latest servo and ESC pulses */
    car_fw_sensors_t sensors;
    uint16_t random[HOST_RANDOM];
    uint32_t random_head, random_tail;
    uint32_t random_starved;
} car_host_t;

size_t car_host_sizeof(void) { return sizeof(car_host_t); }

void car_host_init(car_host_t *h) { memset(h, 0, sizeof(*h)); }

void car_host_set_time(car_host_t *h, uint32_t time_us) { h->time_us = time_us; }

int car_host_push_rx(car_host_t *h, const car_can_frame_t *f)
{
    if (h->rx_head - h->rx_tail >= HOST_QUEUE) return -1;
    h->rx[h->rx_head++ % HOST_QUEUE] = *f;
    return 0;
}

int car_host_pop_tx(car_host_t *h, car_can_frame_t *f)
{
    if (h->tx_head == h->tx_tail) return 0;
    *f = h->tx[h->tx_tail++ % HOST_QUEUE];
    return 1;
}

void car_host_set_sensors(car_host_t *h, const car_fw_sensors_t *s) { h->sensors = *s; }

void car_host_outputs(const car_host_t *h, uint16_t brake[4], uint16_t *servo_us, uint16_t *esc_us)
{
    memcpy(brake, h->brake, sizeof(h->brake));
    *servo_us = h->servo_us;
    *esc_us = h->esc_us;
}

/** Room left in the random pool. */
uint32_t car_host_random_room(const car_host_t *h) { return HOST_RANDOM - (h->random_head - h->random_tail); }

int car_host_push_random(car_host_t *h, uint16_t value)
{
    if (car_host_random_room(h) == 0u) return -1;
    h->random[h->random_head++ % HOST_RANDOM] = value;
    return 0;
}

uint32_t car_host_random_starved(const car_host_t *h) { return h->random_starved; }

/* ---- car_hal.h ---- */

uint32_t car_hal_time_us(void *ctx) { return ((car_host_t *)ctx)->time_us; }

bool car_hal_can_receive(void *ctx, car_can_frame_t *frame)
{
    car_host_t *h = ctx;
    if (h->rx_head == h->rx_tail) return false;
    *frame = h->rx[h->rx_tail++ % HOST_QUEUE];
    return true;
}

bool car_hal_can_send(void *ctx, const car_can_frame_t *frame)
{
    car_host_t *h = ctx;
    if (h->tx_head - h->tx_tail >= HOST_QUEUE) return false;
    h->tx[h->tx_head++ % HOST_QUEUE] = *frame;
    return true;
}

void car_hal_brake_pwm(void *ctx, const uint16_t duty_permille[4])
{
    memcpy(((car_host_t *)ctx)->brake, duty_permille, 4u * sizeof(uint16_t));
}

void car_hal_steer_drive(void *ctx, uint16_t servo_pulse_us, uint16_t esc_pulse_us)
{
    car_host_t *h = ctx;
    h->servo_us = servo_pulse_us;
    h->esc_us = esc_pulse_us;
}

void car_hal_read_imu(void *ctx, int32_t accel_raw[3], int32_t gyro_raw[3])
{
    car_host_t *h = ctx;
    memcpy(accel_raw, h->sensors.accel, sizeof(h->sensors.accel));
    memcpy(gyro_raw, h->sensors.gyro, sizeof(h->sensors.gyro));
}

void car_hal_read_wheel_speed(void *ctx, int32_t speed_raw[4])
{
    memcpy(speed_raw, ((car_host_t *)ctx)->sensors.wheel_speed, 4u * sizeof(int32_t));
}

void car_hal_read_steer_battery(void *ctx, int32_t *steer_raw, int32_t *battery_raw)
{
    car_host_t *h = ctx;
    *steer_raw = h->sensors.steer;
    *battery_raw = h->sensors.battery;
}

uint16_t car_hal_random16(void *ctx)
{
    car_host_t *h = ctx;
    if (h->random_head == h->random_tail) {
        uint8_t bytes[2] = {0u, 0u};
        FILE *source = fopen("/dev/urandom", "rb");
        size_t got = 0u;
        h->random_starved++; /* Python keeps the pool full; this only shows in a test */
        if (source != NULL) {
            got = fread(bytes, 1u, sizeof(bytes), source);
            (void)fclose(source);
        }
        return got == sizeof(bytes) ? (uint16_t)(bytes[0] | (bytes[1] << 8)) : (uint16_t)(0x9E37u * h->random_starved);
    }
    return h->random[h->random_tail++ % HOST_RANDOM];
}
