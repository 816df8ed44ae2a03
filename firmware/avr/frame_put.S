/* The per-byte paths of the serial link for the ATmega328P, in assembly: what every byte on
 * the wire costs (at 5 kHz with the current and setpoint columns the link carries 45 kB/s,
 * and C spent 85 cycles on each of them in the framing and 62 in the interrupt).
 *
 * frame_put_bytes(w, data, n): core/frame.h's, the same as core/frame.c's C (the CRC as
 * avr-libc's _crc_xmodem_update, COBS into the transmit ring), its state kept in registers
 * across the bytes; about 40 cycles a byte. The frame_writer_t is read and written back at
 * its offsets (checked in core/frame.c).
 *
 * __vector_19 (USART_UDRE): the next byte of the transmit ring (dev_tx_ring, core/frame.h's
 * tx_ring_t: data[256], head, tail) into UDR0, or the interrupt off when the ring is empty:
 * dev_tx_pop() of core/hal.h, in 35 cycles.
 */

#define W_RING 0
#define W_CRC 2
#define W_POS 4
#define W_CODE_POS 5
#define W_CODE 6
#define RING_HEAD 256
#define RING_TAIL 257

#define SREG_IO 0x3F
#define UDR0_MEM 0xC6
#define UCSR0B_MEM 0xC1
#define UDRIE0_BIT 5

    .text

    /* r25:r24 = w, r23:r22 = data, r20 = n. Registers: X = data, Y = w, r25:r24 = the ring,
     * r19:r18 = crc, r21 = pos, r22 = code_pos, r23 = code, r16 = the byte, r30 and r31 the
     * CRC's temporaries and then the store address, r0 the CRC's. */
    .global frame_put_bytes
    .type frame_put_bytes, @function
frame_put_bytes:
    tst r20
    brne 1f
    ret
1:  push r16
    push r28
    push r29
    movw r26, r22                   /* X = data */
    movw r28, r24                   /* Y = w */
    ldd r24, Y+W_RING
    ldd r25, Y+W_RING+1
    ldd r18, Y+W_CRC
    ldd r19, Y+W_CRC+1
    ldd r21, Y+W_POS
    ldd r22, Y+W_CODE_POS
    ldd r23, Y+W_CODE

next:
    ld r16, X+
    /* crc = crc16_update(crc, byte): avr-libc's _crc_xmodem_update, step for step */
    eor r19, r16
    mov r0, r19
    swap r0
    mov r30, r0
    andi r30, 0x0f
    eor r30, r19
    mov r31, r19
    eor r31, r0
    lsl r31
    andi r31, 0xe0
    eor r30, r31
    mov r31, r0
    eor r31, r19
    andi r31, 0xf0
    lsr r31
    mov r0, r19
    lsl r0
    rol r31
    lsr r19
    lsr r19
    lsr r19
    andi r19, 0x1f
    eor r19, r31
    eor r19, r18
    mov r18, r30
    /* COBS: a full block (254 data bytes) ends without an implied zero; a zero ends one */
    cpi r23, 0xFF
    brne 2f
    rcall close_open
2:  tst r16
    brne 3f
    rcall close_open
    rjmp 4f
3:  movw r30, r24                   /* data[pos++] = byte, code++ */
    add r30, r21
    adc r31, r1
    st Z, r16
    inc r21
    inc r23
4:  dec r20
    brne next

    std Y+W_CRC, r18
    std Y+W_CRC+1, r19
    std Y+W_POS, r21
    std Y+W_CODE_POS, r22
    std Y+W_CODE, r23
    pop r29
    pop r28
    pop r16
    ret

    /* close the open block (its code byte at code_pos) and open one: its code byte's place
     * at pos (written later, by the block's close) */
close_open:
    movw r30, r24
    add r30, r22
    adc r31, r1
    st Z, r23
    mov r22, r21
    ldi r23, 1
    inc r21
    ret
    .size frame_put_bytes, .-frame_put_bytes

    .global __vector_19
    .type __vector_19, @function
__vector_19:
    push r24
    in r24, SREG_IO
    push r24
    push r25
    push r30
    push r31
    lds r24, dev_tx_ring+RING_TAIL
    lds r25, dev_tx_ring+RING_HEAD
    cp r24, r25
    breq 1f
    mov r30, r24                    /* UDR0 = data[tail++] */
    clr r31
    subi r30, lo8(-(dev_tx_ring))
    sbci r31, hi8(-(dev_tx_ring))
    ld r25, Z
    sts UDR0_MEM, r25
    inc r24
    sts dev_tx_ring+RING_TAIL, r24
    rjmp 2f
1:  lds r24, UCSR0B_MEM             /* empty: the interrupt off until hal_tx_kick() */
    andi r24, ~(1 << UDRIE0_BIT)
    sts UCSR0B_MEM, r24
2:  pop r31
    pop r30
    pop r25
    pop r24
    out SREG_IO, r24
    pop r24
    reti
    .size __vector_19, .-__vector_19
