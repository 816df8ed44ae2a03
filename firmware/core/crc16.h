/* CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final XOR), as docs/protocol.md. */
#ifndef MOTORID_CRC16_H
#define MOTORID_CRC16_H

#include <stddef.h>
#include <stdint.h>

/* Add one byte to a running CRC-16/XMODEM (same result as avr-libc _crc_xmodem_update). */
static inline uint16_t crc16_update(uint16_t crc, uint8_t byte)
{
    /* Byte-wise form of the MSB-first 0x1021 register: no loop, no table. */
    crc = (uint16_t)((crc >> 8) | (crc << 8));
    crc ^= byte;
    crc ^= (uint16_t)((crc & 0xFFu) >> 4);
    crc ^= (uint16_t)(crc << 12);
    crc ^= (uint16_t)((crc & 0xFFu) << 5);
    return crc;
}

/* CRC-16/XMODEM of a whole buffer (check value 0x31C3 for "123456789"). */
uint16_t crc16_xmodem(const uint8_t *data, size_t len);

#endif
