/* The closed-loop PI of core/speed_loop.h for the ATmega328P: the same arithmetic as the C in
 * core/speed_loop.c (the specification), in about 140 cycles instead of about 450, so that the
 * closed-loop tick fits its budget at 5 kHz (firmware/README.md, Timing). `make test-avr` runs
 * the shared vectors of tests/vectors through it in simavr.
 *
 * speed_loop_core, for avr/tick.S: Z = the speed_loop_t, r23:r22 = r, r21:r20 = dcount; u in
 * r25:r24. It uses r0, r1 (zero again on return) and r16..r27, keeps Y and Z. The fields are
 * read at the offsets of speed_loop_t (checked in core/speed_loop.c). The registers: e in
 * r23:r22, 16 dcount from r21:r20, I_new in r19:r18:r17:r16, p and then x = sat32(p + I_new)
 * in r27:r26:r25:r24; r20 holds zero once dcount is used, r21 one byte of a gain or a bound at
 * a time, r1:r0 the products.
 *
 * speed_loop_step, the C function of core/speed_loop.h (avr-gcc's convention: s in r25:r24, r
 * in r23:r22, dcount in r21:r20, the result in r25:r24; r16 and r17 are saved here).
 */

    .text
    .global speed_loop_step
    .type speed_loop_step, @function
speed_loop_step:
    push r16
    push r17
    movw r30, r24
    rcall speed_loop_core
    pop r17
    pop r16
    ret
    .size speed_loop_step, .-speed_loop_step

    .global speed_loop_core
    .type speed_loop_core, @function
speed_loop_core:
    /* e = sat16(r - 16 dcount), in 24 bits first: r27:r23:r22 */
    ldi r16, 16
    mul r20, r16                /* 16 dcount = 16 lo + 256 (16 hi), hi signed */
    mov r26, r0
    mov r27, r1
    mulsu r21, r16
    add r27, r0
    clr r20                     /* r20 = 0 from here on (eor: C stays) */
    mov r17, r1
    adc r17, r20                /* r17:r27:r26 = 16 dcount */
    clr r16                     /* r's sign byte */
    sbrc r23, 7
    com r16
    sub r22, r26
    sbc r23, r27
    sbc r16, r17
    mov r0, r23
    lsl r0
    sbc r0, r0                  /* the sign extension r23 would have */
    cp r16, r0
    breq 1f                     /* it fits 16 bits */
    ldi r22, 0xFF               /* else saturate: 0x7FFF, or 0x8000 below */
    ldi r23, 0x7F
    sbrs r16, 7
    rjmp 1f
    ldi r22, 0x00
    ldi r23, 0x80
1:  /* e = r23:r22 */

    /* p = kp e into r27:r26:r25:r24 (kp >= 0: signed e times unsigned kp) */
    ld r21, Z                   /* kp lo */
    mul r22, r21
    movw r24, r0
    mulsu r23, r21              /* C = the sign of eh kl */
    sbc r27, r27                /* its sign extension */
    mov r26, r1
    add r25, r0
    adc r26, r20
    adc r27, r20
    ldd r21, Z+1                /* kp hi */
    mul r22, r21
    add r25, r0
    adc r26, r1
    adc r27, r20
    mulsu r23, r21
    add r26, r0
    adc r27, r1

    /* I_new = sat32(I + ki e) into r19:r18:r17:r16 */
    ldd r21, Z+2                /* ki lo */
    mul r22, r21
    movw r16, r0
    mulsu r23, r21
    sbc r19, r19
    mov r18, r1
    add r17, r0
    adc r18, r20
    adc r19, r20
    ldd r21, Z+3                /* ki hi */
    mul r22, r21
    add r17, r0
    adc r18, r1
    adc r19, r20
    mulsu r23, r21
    add r18, r0
    adc r19, r1
    ldd r21, Z+16               /* + I (ldd leaves the flags alone) */
    add r16, r21
    ldd r21, Z+17
    adc r17, r21
    ldd r21, Z+18
    adc r18, r21
    ldd r21, Z+19
    adc r19, r21
    brvc 2f
    ldi r16, 0xFF               /* overflow: the wrapped sum has the wrong sign */
    ldi r17, 0xFF
    ldi r18, 0xFF
    sbrs r19, 7
    rjmp 3f
    ldi r19, 0x7F               /* two positives: INT32_MAX */
    rjmp 2f
3:
    ldi r16, 0x00               /* two negatives: INT32_MIN */
    ldi r17, 0x00
    ldi r18, 0x00
    ldi r19, 0x80
2:

    /* x = sat32(p + I_new) into r27:r26:r25:r24 */
    add r24, r16
    adc r25, r17
    adc r26, r18
    adc r27, r19
    brvc 4f
    ldi r24, 0xFF
    ldi r25, 0xFF
    ldi r26, 0xFF
    sbrs r27, 7
    rjmp 5f
    ldi r27, 0x7F
    rjmp 4f
5:
    ldi r24, 0x00
    ldi r25, 0x00
    ldi r26, 0x00
    ldi r27, 0x80
4:

    /* The clamp from x alone: u = limit exactly when x >= top = limit << shift (v >= limit),
     * u = -limit exactly when x < bottom = (1 - limit) << shift (v <= -limit). */
    sbrc r27, 7
    rjmp 6f
    ldd r21, Z+20
    cp r24, r21
    ldd r21, Z+21
    cpc r25, r21
    ldd r21, Z+22
    cpc r26, r21
    ldd r21, Z+23
    cpc r27, r21
    brlt 7f
    rjmp high
6:  ldd r21, Z+24
    cp r24, r21
    ldd r21, Z+25
    cpc r25, r21
    ldd r21, Z+26
    cpc r26, r21
    ldd r21, Z+27
    cpc r27, r21
    brge 7f
    rjmp low

    /* |v| < limit: v is bits 8..23 of x' 2^(8 - shift % 8), x' the low 24 bits of x >> 8
     * (shift >= 8) or of x, modulo 2^24; I = I_new; not saturated */
7:  std Z+16, r16
    std Z+17, r17
    std Z+18, r18
    std Z+19, r19
    ldd r21, Z+4                /* shift */
    sbrs r21, 3
    rjmp 8f
    mov r24, r25
    mov r25, r26
    mov r26, r27
8:  ldd r21, Z+13               /* scale */
    tst r21
    brne 18f
    rjmp reset                  /* shift % 8 == 0: v = x' */
18: mul r24, r21
    mov r24, r1
    mul r25, r21
    add r24, r0
    mov r25, r1
    adc r25, r20
    mul r26, r21
    add r25, r0
    rjmp reset

    /* u = limit: saturated toward e when e > 0, and then I is held if v > limit, that is
     * x >= above = (limit + 1) << shift */
high:
    sbrc r23, 7
    rjmp 10f                    /* e < 0 */
    mov r0, r22
    or r0, r23
    breq 10f                    /* e == 0 */
    ldd r21, Z+28               /* x >= above: hold */
    cp r24, r21
    ldd r21, Z+29
    cpc r25, r21
    ldd r21, Z+30
    cpc r26, r21
    ldd r21, Z+31
    cpc r27, r21
    brge 11f
    std Z+16, r16
    std Z+17, r17
    std Z+18, r18
    std Z+19, r19
11: ldd r24, Z+14               /* u = limit, |e| = e */
    ldd r25, Z+15
    movw r26, r22
    rjmp toward
10: std Z+16, r16               /* e <= 0: I = I_new, not toward */
    std Z+17, r17
    std Z+18, r18
    std Z+19, r19
    ldd r24, Z+14
    ldd r25, Z+15
    rjmp reset

    /* u = -limit: saturated toward e when e < 0, and then I is held if v < -limit, that is
     * x < below = -limit << shift */
low:
    sbrs r23, 7
    rjmp 12f                    /* e >= 0 */
    ldd r21, Z+32               /* x < below: hold */
    cp r24, r21
    ldd r21, Z+33
    cpc r25, r21
    ldd r21, Z+34
    cpc r26, r21
    ldd r21, Z+35
    cpc r27, r21
    brlt 13f
    std Z+16, r16
    std Z+17, r17
    std Z+18, r18
    std Z+19, r19
13: ldd r24, Z+14               /* u = -limit, |e| = -e (up to 32768) */
    ldd r25, Z+15
    com r25
    neg r24
    sbci r25, 0xFF
    clr r26
    clr r27
    sub r26, r22
    sbc r27, r23
    rjmp toward
12: std Z+16, r16               /* e >= 0: I = I_new, not toward */
    std Z+17, r17
    std Z+18, r18
    std Z+19, r19
    ldd r24, Z+14
    ldd r25, Z+15
    com r25
    neg r24
    sbci r25, 0xFF

    /* not saturated toward e: a run is over */
reset:
    ldd r21, Z+38               /* detect */
    tst r21
    breq 14f
    std Z+10, r20               /* run = 0 */
    std Z+11, r20
14: clr r1
    ret

    /* saturated toward e, |e| in r27:r26: a run goes on; from its runaway_samples-th
     * sample on, |e| > e0 + 16 margin is a runaway. With detect set, 16 margin < 32768:
     * the bound fits 16 bits (|e| <= 32768). run stops counting at runaway_samples. */
toward:
    ldd r21, Z+38               /* detect: runaway_samples != 0, limit != 0, margin < 2048 */
    tst r21
    breq 14b
    ldd r16, Z+10               /* run */
    ldd r17, Z+11
    mov r0, r16
    or r0, r17
    brne 15f
    ldd r18, Z+8                /* a new run: bound = |e| + 16 margin */
    ldd r19, Z+9                /* (runaway_margin, times 16) */
    swap r19
    andi r19, 0xF0
    mov r21, r18
    swap r21
    andi r21, 0x0F
    or r19, r21
    swap r18
    andi r18, 0xF0
    add r18, r26
    adc r19, r27
    std Z+36, r18
    std Z+37, r19
15: ldd r18, Z+6                /* runaway_samples */
    ldd r19, Z+7
    cp r16, r18
    cpc r17, r19
    brcc 16f                    /* run >= runaway_samples: check */
    subi r16, 0xFF              /* run + 1 */
    sbci r17, 0xFF
    std Z+10, r16
    std Z+11, r17
    cp r16, r18
    cpc r17, r19
    brne 14b                    /* not yet runaway_samples long */
16: ldd r18, Z+36               /* bound < |e|: runaway */
    ldd r19, Z+37
    cp r18, r26
    cpc r19, r27
    brcc 14b
    ldi r21, 1
    std Z+12, r21
    rjmp 14b
    .size speed_loop_core, .-speed_loop_core
