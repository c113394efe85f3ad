/* Bare-metal start for the instruction-count benchmark under QEMU (mps2-an500 = Cortex-M7,
 * mps2-an386 = Cortex-M4F): a vector table, the FPU switched on, then newlib's semihosting
 * crt0 (_start: .bss, constructors, main, exit). Not board firmware. */
#include <stdint.h>

extern void _start(void);
extern uint32_t __stack;

void Reset_Handler(void) {
  volatile uint32_t* cpacr = (volatile uint32_t*)0xE000ED88u;
  *cpacr |= 0xFu << 20; /* CP10, CP11 full access */
  __asm volatile("dsb\n isb");
  _start();
  for (;;) {
  }
}

static void Fault_Handler(void) {
  for (;;) {
  }
}

__attribute__((section(".vectors"), used)) const void* const g_vectors[16] = {
    &__stack, (const void*)Reset_Handler, (const void*)Fault_Handler, (const void*)Fault_Handler,
    (const void*)Fault_Handler, (const void*)Fault_Handler, (const void*)Fault_Handler, 0, 0, 0, 0,
    (const void*)Fault_Handler, (const void*)Fault_Handler, 0, (const void*)Fault_Handler,
    (const void*)Fault_Handler};
