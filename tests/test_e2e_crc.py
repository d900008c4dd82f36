"""The table-driven E2E CRCs against AUTOSAR's check values and cantools' bit-by-bit ones."""

import random

import pytest
from cantools.autosar.end_to_end import compute_profile2_crc, compute_profile5_crc

from harness.can.e2e_crc import crc8_h2f, crc16_ccitt_false, profile2_crc, profile5_crc

RNG = random.Random(20261214)
PAYLOADS = [bytes(RNG.getrandbits(8) for _ in range(length)) for length in (4, 5, 7, 8) for _ in range(12)]
PAYLOADS += [bytes(8), b"\xff" * 8, bytes(range(8))]


def test_the_crcs_meet_autosar_check_values():
    """AUTOSAR Specification of CRC Routines: the CRC of the ASCII digits "123456789"."""
    assert crc8_h2f(b"123456789") == 0xDF
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc8_h2f(b"") == 0x00 and crc16_ccitt_false(b"") == 0xFFFF  # initial value, final XOR


@pytest.mark.parametrize("data_id", range(256))
def test_profile2_equals_cantools_for_every_data_id(data_id):
    for payload in PAYLOADS:
        assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


def test_profile5_equals_cantools():
    data_ids = [0, 0xFF, 0x100, 0x1234, 0x1235, 0xFFFF] + RNG.sample(range(0x10000), 300)
    for data_id in data_ids:
        for payload in RNG.sample(PAYLOADS, 6):
            assert profile5_crc(payload, data_id) == compute_profile5_crc(payload, data_id)
    for payload in PAYLOADS:
        assert profile5_crc(payload, 0x1234) == compute_profile5_crc(payload, 0x1234)


def test_a_data_id_beyond_its_bytes_is_refused():
    with pytest.raises(OverflowError):
        profile2_crc(bytes(8), 256)
    with pytest.raises(OverflowError):
        profile5_crc(bytes(8), 0x10000)
