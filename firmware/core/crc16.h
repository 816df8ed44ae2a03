/* CRC-16 of docs/protocol.md: polynomial 0x1021, MSB first, no reflection, no final XOR.
 * The initial value is tied to the protocol version (core/protocol.h): 0x0000 for v1
 * (CRC-16/XMODEM), 0xFFFF for v2 and later (CRC-16/CCITT-FALSE), so that zero bytes in
 * front of a v2 payload change its CRC. */
#ifndef MOTORID_CRC16_H
#define MOTORID_CRC16_H

#include <stddef.h>
#include <stdint.h>

#if defined(__GNUC__)
#define CRC16_INLINE static inline __attribute__((always_inline))
#else
#define CRC16_INLINE static inline
#endif

#define CRC16_INIT_V1 0x0000u /* CRC-16/XMODEM: check value 0x31C3 for "123456789" */
#define CRC16_INIT_V2 0xFFFFu /* CRC-16/CCITT-FALSE: check value 0x29B1 for "123456789" */

/* Add one byte to a running CRC (same result as avr-libc _crc_xmodem_update). */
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

/* CRC of a whole buffer, starting from init (CRC16_INIT_V1 or CRC16_INIT_V2). */
uint16_t crc16(const uint8_t *data, size_t len, uint16_t init);

#endif
