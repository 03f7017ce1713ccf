/* Cortex-M3 of the paper: 512 kB flash, 96 kB RAM. Code runs from the flash region (QEMU's mps2-an385
 * maps SSRAM1 at 0x0), data and the stack reserve live in RAM. The regions are the real chip's, so a build
 * that does not fit fails at link time with "region `RAM' overflowed" (or FLASH). */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 512K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 96K
}

/* Stack reserve in bytes: set by the Makefile (--defsym=__stack_size=...). */
__stack_size = DEFINED(__stack_size) ? __stack_size : 0x1000;

ENTRY(Reset_Handler)

SECTIONS
{
    .isr_vector : ALIGN(4)
    {
        KEEP(*(.isr_vector))
    } > FLASH

    .text : ALIGN(4)
    {
        *(.text .text.*)
        *(.rodata .rodata.*)
        KEEP(*(.init))
        KEEP(*(.fini))
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : ALIGN(4)
    {
        *(.ARM.exidx* .gnu.linkonce.armexidx.*)
    } > FLASH

    _sidata = LOADADDR(.data);

    .data : ALIGN(4)
    {
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) : ALIGN(4)
    {
        _sbss = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
        end = .; /* no heap: nothing may call malloc; newlib's sbrk would fail here */
    } > RAM

    .stack (NOLOAD) : ALIGN(8)
    {
        _stack_bottom = .;
        . = . + __stack_size;
        . = ALIGN(8);
        _estack = .;
    } > RAM

    /DISCARD/ : { *(.ARM.attributes.discard) }
}

ASSERT(__stack_size >= 1024, "stack reserve below 1 kB")
