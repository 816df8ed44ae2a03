/* CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final XOR), as docs/protocol.md. */
#ifndef MOTORID_CRC16_H
#define MOTORID_CRC16_H

#include <stddef.h>
#include <stdint.h>

#if defined(__GNUC__)
#define CRC16_INLINE static inline __attribute__((always_inline))
#else
#define CRC16_INLINE static inline
#endif

/* Add one byte to a running CRC-16/XMODEM (same result as avr-libc _crc_xmodem_update). */
CRC16_INLINE uint16_t crc16_update(uint16_t crc, uint8_t byte)
{
    /* Byte-wise form of the MSB-first 0x1021 register, written in 8-bit operations so that
     * an 8-bit CPU needs no multi-bit 16-bit shifts: x = top byte ^ input, folded once;
     * crc' = (crc << 8) ^ (x << 12) ^ (x << 5) ^ x. */
    uint8_t x = (uint8_t)((crc >> 8) ^ byte);
    x ^= (uint8_t)(x >> 4);
    uint8_t hi = (uint8_t)((uint8_t)crc ^ (uint8_t)(x << 4) ^ (uint8_t)(x >> 3));
    uint8_t lo = (uint8_t)((uint8_t)(x << 5) ^ x);
    return (uint16_t)((hi << 8) | lo);
}

/* CRC-16/XMODEM of a whole buffer (check value 0x31C3 for "123456789"). */
uint16_t crc16_xmodem(const uint8_t *data, size_t len);

#endif
