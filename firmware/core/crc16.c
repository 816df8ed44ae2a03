#include "crc16.h"

uint16_t crc16_xmodem(const uint8_t *data, size_t len)
{
    uint16_t crc = 0;
    while (len--) {
        crc = crc16_update(crc, *data++);
    }
    return crc;
}
