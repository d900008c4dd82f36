"""Reference implementations of the AUTOSAR E2E CRCs, bit by bit, for the CAN tests."""


def crc8_h2f(data: bytes) -> int:
    """AUTOSAR CRC-8 (polynomial 0x2F, init 0xFF, final xor 0xFF), bit by bit."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def crc16_ccitt(data: bytes) -> int:
    """AUTOSAR CRC-16 (CCITT, polynomial 0x1021, init 0xFFFF, no final xor), bit by bit."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc
