/**
 * @file board.h
 *
 * @brief What the STM32F405 example port's files share: the sensor readings the drivers write, the safe state.
 */

#ifndef BOARD_H
#define BOARD_H

#include <stdint.h>

#include "car_fw.h"

#define REG(addr) (*(volatile uint32_t *)(addr))

/** Latest sensor readings in raw DBC units (car_hal.h), written by imu_poll() and the encoder driver. */
extern volatile car_fw_sensors_t board_sensors;

/** Brakes released, ESC neutral, servo centred; safe from any context (reset, fault handlers, NMI). */
void board_safe_outputs(void);

/** The end of every fault path: board_safe_outputs(), then spin without refreshing the IWDG (reset). */
void board_fault(void) __attribute__((noreturn));

#endif
