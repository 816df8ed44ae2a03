/* The sample tick of core/tick.h for the ATmega328P, in assembly: the Timer1 interrupt, step
 * for step as the C of core/tick.c (the specification, which core/'s host tests run) in
 * fewer cycles, so that the closed-loop tick fits its budget at 5 kHz (firmware/README.md,
 * Timing). The firmware tests run it in simavr (tests/test_firmware*.py: every row against
 * the excitation's definition, the speed loop's arithmetic and the plant's current).
 *
 * __vector_11 (TIMER1_COMPA): saves what it and speed_loop_core use, reads the current
 * channel's last conversion and starts the next one at once (its sample-and-hold closes 1.5
 * ADC clocks, 12 us, after), reads the encoder count, lets other interrupts in again (at 1
 * Mbaud a character arrives every 10 us and the UART holds three: the receive interrupt
 * cannot wait for the whole tick; nothing else touches the tick's state), runs the tick, and
 * sets the pins for its duty, as avr/hal_avr.c's hal_pwm_set() does (not when it is not
 * sampling).
 *
 * The tick: r25:r24 = encoder count, r23:r22 = current, then the duty. It uses r0, r1 (zero)
 * and r16..r31: Y = dev_tick_state, Z = the row at s_head, X = the setpoint ring; r21:r20 =
 * dcount, r23:r22 = the sample's value, r18 its slot, r19 its lap byte, r17 1 when found,
 * r16 the fault. The state is read at the offsets of tick_t and setpoint_ring_t (checked in
 * core/tick.c).
 */

#define T_TICKS 0
#define T_PERIOD 2
#define T_PHASE 4
#define T_FLAGS 5
#define T_ROW_PENDING 6
#define T_S_HEAD 7
#define T_FREE_ROWS 8
#define T_RING_END 9
#define T_ROW_BYTES 10
#define T_SETPOINT_AT 11
#define T_END_FAULT 12
#define T_TICK_STOPPED 13
#define T_LAST_COUNT 14
#define T_LIMIT 16
#define T_UNDERRUN_DUTY 18
#define T_OVERRUNS 20
#define T_UNDERRUNS 22
#define T_END_NEXT 24
#define T_LOOP 28
#define LOOP_RUN 10
#define LOOP_RUNAWAY 12

#define R_LAP 128
#define R_NEXT_LO 192
#define R_NEXT_HI 194

#define PHASE_SAMPLING 1
#define PHASE_ENDED 2
#define FLAG_CLOSED_LOOP 0
#define FLAG_STREAM 1
#define FLAG_CURRENT 2
#define FLAG_SETPOINT 3
#define FAULT_OVERRUN 3
#define FAULT_RUNAWAY 6
#define ROW_CURRENT_OFFSET 4

/* I/O (data-space addresses for lds/sts, I/O addresses for in/out/sbi/cbi) */
#define SREG_IO 0x3F
#define ADCL_MEM 0x78
#define ADCH_MEM 0x79
#define ADCSRA_MEM 0x7A
#define ADC_START 0xC7               /* ADEN | ADSC | prescaler 128, as avr/hal_avr.c */
#define PORTB_IO 0x05
#define PORTD_IO 0x0B
#define TCCR0A_IO 0x24
#define OCR0A_IO 0x27
#define DIR2_BIT 0                   /* PB0 */
#define DIR1_BIT 7                   /* PD7 */
#define PWM_BIT 6                    /* PD6 */
#define TCCR0A_OFF 0x03              /* WGM01 | WGM00: fast PWM, OC0A disconnected */
#define TCCR0A_ON 0x83               /* COM0A1 | WGM01 | WGM00 */

    .text

    .global __vector_11
    .type __vector_11, @function
__vector_11:
    push r0
    in r0, SREG_IO
    push r0
    push r16
    push r22
    push r23
    lds r22, ADCL_MEM               /* the conversion the last tick started has ended */
    lds r23, ADCH_MEM
    ldi r16, ADC_START              /* this sample's conversion */
    sts ADCSRA_MEM, r16
    push r1
    clr r1
    push r17
    push r18
    push r19
    push r20
    push r21
    push r24
    push r25
    push r26
    push r27
    push r28
    push r29
    push r30
    push r31
    lds r24, port_encoder_count
    lds r25, port_encoder_count+1
    sei                             /* the UART and the encoder may interrupt from here on */


    /* the tick */
    ldi r28, lo8(dev_tick_state)
    ldi r29, hi8(dev_tick_state)

    /* one more tick for the main loop to count into the device clock */
    ldd r20, Y+T_TICKS
    ldd r21, Y+T_TICKS+1
    subi r20, 0xFF
    sbci r21, 0xFF
    std Y+T_TICKS, r20
    std Y+T_TICKS+1, r21
    ldd r20, Y+T_PHASE
    cpi r20, PHASE_SAMPLING
    breq 2f
    rjmp done                       /* not sampling: the pins as they are */

    /* Z = the row at s_head; row k - 1 there gets the current of the conversion its tick
     * started, and goes to the main loop */
2:  ldd r20, Y+T_S_HEAD
    mov r30, r20
    clr r31
    subi r30, lo8(-(dev_samples))
    sbci r31, hi8(-(dev_samples))
    ldd r21, Y+T_ROW_PENDING
    tst r21
    breq 3f
    std Z+ROW_CURRENT_OFFSET, r22
    std Z+ROW_CURRENT_OFFSET+1, r23
    std Y+T_ROW_PENDING, r1
    ldd r21, Y+T_ROW_BYTES
    add r20, r21
    add r30, r21
    adc r31, r1
    ldd r21, Y+T_RING_END
    cp r20, r21
    brne 4f
    clr r20
    ldi r30, lo8(dev_samples)
    ldi r31, hi8(dev_samples)
4:  std Y+T_S_HEAD, r20

    /* dcount = encoder_count - last_count, into the row */
3:  ldd r20, Y+T_LAST_COUNT
    ldd r21, Y+T_LAST_COUNT+1
    std Y+T_LAST_COUNT, r24
    std Y+T_LAST_COUNT+1, r25
    sub r24, r20
    sbc r25, r21
    movw r20, r24
    std Z+2, r20
    std Z+3, r21

    /* the value of sample k: its slot k mod 64 holds it when its lap byte is
     * 0x80 | (k >> 6) mod 128; the slot is emptied either way, the cursor moves on */
    lds r24, dev_setpoints+R_NEXT_LO
    lds r25, dev_setpoints+R_NEXT_LO+1
    movw r18, r24
    lsl r18
    rol r19
    lsl r18
    rol r19
    andi r19, 0x7F
    ori r19, 0x80                   /* lap byte */
    mov r18, r24
    andi r18, 63                    /* slot */
    adiw r24, 1
    sts dev_setpoints+R_NEXT_LO, r24
    sts dev_setpoints+R_NEXT_LO+1, r25
    brne 5f
    lds r24, dev_setpoints+R_NEXT_HI
    lds r25, dev_setpoints+R_NEXT_HI+1
    adiw r24, 1
    sts dev_setpoints+R_NEXT_HI, r24
    sts dev_setpoints+R_NEXT_HI+1, r25
5:  mov r26, r18
    clr r27
    subi r26, lo8(-(dev_setpoints+R_LAP))
    sbci r27, hi8(-(dev_setpoints+R_LAP))
    ld r0, X
    st X, r1
    clr r16                         /* fault */
    clr r17                         /* found */
    clr r22                         /* value */
    clr r23
    cp r0, r19
    brne 6f
    inc r17
    mov r26, r18
    lsl r26
    clr r27
    subi r26, lo8(-(dev_setpoints))
    sbci r27, hi8(-(dev_setpoints))
    ld r22, X+
    ld r23, X
    ldd r24, Y+T_FLAGS
    sbrs r24, FLAG_STREAM
    rjmp 9f
    rjmp 7f

    /* not there: at k = n_samples the samples are over (nobody stores a value for sample
     * n), a STREAM sample is an underrun, a generated one a main loop a ring behind */
6:  lds r24, dev_setpoints+R_NEXT_LO
    ldd r0, Y+T_END_NEXT
    cp r24, r0
    lds r24, dev_setpoints+R_NEXT_LO+1
    ldd r0, Y+T_END_NEXT+1
    cpc r24, r0
    lds r24, dev_setpoints+R_NEXT_HI
    ldd r0, Y+T_END_NEXT+2
    cpc r24, r0
    lds r24, dev_setpoints+R_NEXT_HI+1
    ldd r0, Y+T_END_NEXT+3
    cpc r24, r0
    brne 8f
    ldi r24, 1
    std Y+T_TICK_STOPPED, r24
    ldi r24, PHASE_ENDED
    std Y+T_PHASE, r24
    clr r24                         /* output 0 */
    clr r25
    rjmp apply
8:  ldd r24, Y+T_FLAGS
    sbrc r24, FLAG_STREAM
    rjmp 7f
    ldi r16, FAULT_OVERRUN
    rjmp 9f

    /* STREAM: an underrun sets bit k mod 64 of the underrun bits (the main loop clears
     * them as it sends the rows: a sample found leaves its bit clear) */
7:  tst r17
    brne 9f
    ldi r25, 1                      /* 1 << (slot & 7), in constant time */
    sbrc r18, 0
    lsl r25
    sbrc r18, 1
    lsl r25
    sbrc r18, 1
    lsl r25
    sbrc r18, 2
    swap r25
    mov r26, r18
    lsr r26
    lsr r26
    lsr r26
    clr r27
    subi r26, lo8(-(dev_underrun_bits))
    sbci r27, hi8(-(dev_underrun_bits))
    ld r24, X
    or r24, r25
    st X, r24
    ldd r24, Y+T_UNDERRUNS
    ldd r25, Y+T_UNDERRUNS+1
    adiw r24, 1
    std Y+T_UNDERRUNS, r24
    std Y+T_UNDERRUNS+1, r25

    /* the setpoint column (0 for an underrun) */
9:  ldd r24, Y+T_FLAGS
    sbrs r24, FLAG_SETPOINT
    rjmp 11f
    sbrs r24, FLAG_CURRENT
    rjmp 12f
    std Z+6, r22
    std Z+7, r23
    rjmp 11f
12: std Z+4, r22
    std Z+5, r23

    /* the duty */
11: tst r17
    brne 13f
    ldd r24, Y+T_UNDERRUN_DUTY      /* an underrun: underrun_duty, the loop held */
    ldd r25, Y+T_UNDERRUN_DUTY+1
    std Y+T_LOOP+LOOP_RUN, r1
    std Y+T_LOOP+LOOP_RUN+1, r1
    rjmp 16f
13: sbrs r24, FLAG_CLOSED_LOOP
    rjmp 14f
    movw r30, r28                   /* closed loop: the speed loop's duty for the setpoint */
    adiw r30, T_LOOP                /* (no fault: the value was found) */
    rcall speed_loop_core           /* keeps Y; r1 zero again */
    ldd r30, Y+T_S_HEAD             /* Z = the row again */
    clr r31
    subi r30, lo8(-(dev_samples))
    sbci r31, hi8(-(dev_samples))
    clr r16
    ldd r0, Y+T_LOOP+LOOP_RUNAWAY
    sbrs r0, 0
    rjmp 16f
    ldi r16, FAULT_RUNAWAY          /* a runaway: this row records the 0 applied, then stop */
    clr r24
    clr r25
    rjmp 16f
14: ldd r26, Y+T_LIMIT              /* open loop: the value within +-limit */
    ldd r27, Y+T_LIMIT+1
    movw r24, r22
    cp r26, r24
    cpc r27, r25
    brge 15f
    movw r24, r26                   /* value > limit */
    rjmp 16f
15: com r27                         /* -limit */
    neg r26
    sbci r27, 0xFF
    cp r24, r26
    cpc r25, r27
    brge 16f
    movw r24, r26                   /* value < -limit */

    /* no free row: the main loop fell a whole sample ring behind */
16: ldd r20, Y+T_FREE_ROWS
    tst r20
    brne 17f
    ldi r16, FAULT_OVERRUN
17: cpi r16, FAULT_OVERRUN
    breq 18f
    dec r20                         /* the row, with its duty, to the main loop now, or */
    std Y+T_FREE_ROWS, r20          /* with its current at the next tick */
    st Z, r24
    std Z+1, r25
    ldd r21, Y+T_FLAGS
    sbrs r21, FLAG_CURRENT
    rjmp 19f
    ldi r21, 1
    std Y+T_ROW_PENDING, r21
    tst r16
    brne 22f
    rjmp apply
19: ldd r20, Y+T_S_HEAD
    ldd r21, Y+T_ROW_BYTES
    add r20, r21
    ldd r21, Y+T_RING_END
    cpse r20, r21
    rjmp 20f
    clr r20
20: std Y+T_S_HEAD, r20
    tst r16
    brne 22f
    rjmp apply

    /* a runaway's row is in: sampling stops, output zero */
22: std Y+T_END_FAULT, r16
    ldi r24, PHASE_ENDED
    std Y+T_PHASE, r24
    clr r24
    clr r25
    rjmp apply

    /* an overrun stops sampling, with output zero and no row for sample k */
18: ldd r24, Y+T_OVERRUNS
    ldd r25, Y+T_OVERRUNS+1
    adiw r24, 1
    std Y+T_OVERRUNS, r24
    std Y+T_OVERRUNS+1, r25
    std Y+T_END_FAULT, r16
    ldi r24, 1
    std Y+T_TICK_STOPPED, r24
    ldi r24, PHASE_ENDED
    std Y+T_PHASE, r24
    clr r24
    clr r25
    rjmp apply

    /* the pins for the duty in r25:r24 */
apply:
    tst r25
    brmi 2f
    mov r16, r24
    or r16, r25
    breq 3f
    cbi PORTB_IO, DIR2_BIT          /* duty > 0 */
    sbi PORTD_IO, DIR1_BIT
    rjmp 4f
2:  cbi PORTD_IO, DIR1_BIT          /* duty < 0: |duty| */
    sbi PORTB_IO, DIR2_BIT
    com r25
    neg r24
    sbci r25, 0xFF
    rjmp 4f
3:  cbi PORTD_IO, DIR1_BIT          /* duty 0 */
    cbi PORTB_IO, DIR2_BIT
    ldi r16, TCCR0A_OFF
    out TCCR0A_IO, r16
    cbi PORTD_IO, PWM_BIT
    rjmp 5f
4:  tst r25                         /* |duty| >= 256: the pin held high */
    breq 6f
    ldi r16, TCCR0A_OFF
    out TCCR0A_IO, r16
    sbi PORTD_IO, PWM_BIT
    rjmp 5f
6:  dec r24                         /* high for OCR0A + 1 of 256 counts */
    out OCR0A_IO, r24
    ldi r16, TCCR0A_ON
    out TCCR0A_IO, r16

done:
5:  pop r31
    pop r30
    pop r29
    pop r28
    pop r27
    pop r26
    pop r25
    pop r24
    pop r21
    pop r20
    pop r19
    pop r18
    pop r17
    pop r1
    pop r23
    pop r22
    pop r16
    pop r0
    out SREG_IO, r0
    pop r0
    reti
    .size __vector_11, .-__vector_11
