/**
 * @file wheel_encoder.h
 *
 * @brief Example wheel-speed driver: one pulse train per wheel (Hall or optical, WHEEL_PULSES_PER_REV edges
 * per turn) on TIM5's input captures CH1..CH4 (PA0 fl, PA1 fr, PA2 rl, PA3 rr; AF2), TIM5 at 1 MHz.
 *
 * The capture interrupt keeps each wheel's latest edge-to-edge period; wheel_encoder_poll() (once per tick)
 * turns it into the DBC's raw wheel speed (0.05 rad/s): 2 pi / (pulses x period), 0 after no edge for
 * WHEEL_STOP_US. One channel per wheel gives no direction: the speed is reported >= 0 (rolling forward);
 * a quadrature encoder (two channels per wheel) would set the sign.
 */

#ifndef WHEEL_ENCODER_H
#define WHEEL_ENCODER_H

#include <stdint.h>

#define WHEEL_PULSES_PER_REV (12u)
#define WHEEL_STOP_US (200000u) /* no edge for 200 ms: below 2 pi / (12 x 0.2 s) = 2.6 rad/s, reported 0 */
/* raw = 2 pi x 10^6 / (0.05 x pulses x period_us) = WHEEL_RAW_US / period_us */
#define WHEEL_RAW_US (125663706u / WHEEL_PULSES_PER_REV)
#define WHEEL_RAW_MAX (4095)

void wheel_encoder_init(void);
void wheel_encoder_poll(void);

/** Raw wheel speed of one edge-to-edge period (0 = none), saturated at the DBC's maximum. */
int32_t wheel_encoder_raw(uint32_t period_us);

#endif
