/**
 * @file startup.c
 *
 * @brief Reset handler and vector table of the STM32F405/407 example port (no vendor files).
 *
 * The outputs go to their safe state first thing after reset (board_safe_outputs: brake pins low, before
 * .data and .bss exist), and every fault ends in board_fault(): outputs safe, then the independent watchdog
 * (armed by main once the clock and the configuration are good) resets the chip, which boots into BOOT and
 * DISARMED again. An interrupt with no handler here has a 0 vector, which escalates to HardFault: also safe.
 */

#include <stdint.h>
#include <string.h>

#include "board.h"

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
int main(void);
void CAN1_RX0_IRQHandler(void);
void SysTick_Handler(void);
void TIM5_IRQHandler(void);

void Reset_Handler(void)
{
    board_safe_outputs(); /* uses no RAM variables: safe before .data and .bss are set up */
    memcpy(&_sdata, &_sidata, (size_t)((char *)&_edata - (char *)&_sdata));
    memset(&_sbss, 0, (size_t)((char *)&_ebss - (char *)&_sbss));
    (void)main();
    board_fault();
}

/* NMI (the clock security system: the HSE crystal failed), HardFault, MemManage, BusFault, UsageFault. */
static void Fault_Handler(void)
{
    board_fault();
}

typedef void (*vector_t)(void);

#define TIM5_IRQ 50

__attribute__((section(".isr_vector"), used)) static const vector_t vectors[16 + TIM5_IRQ + 1] = {
    (vector_t)(uintptr_t)&_estack, Reset_Handler,
    Fault_Handler, Fault_Handler, Fault_Handler, Fault_Handler, Fault_Handler, /* NMI .. UsageFault */
    0, 0, 0, 0, Fault_Handler, Fault_Handler, 0, Fault_Handler, SysTick_Handler, /* SVC, DebugMon, PendSV */
    [16 + 20] = CAN1_RX0_IRQHandler,
    [16 + TIM5_IRQ] = TIM5_IRQHandler,
};
