/* Framing of the ubswarm serial protocol: COBS + CRC-16/CCITT-FALSE, version, sequence.
 * Portable C++ (no Arduino, no allocation): built for the AVR and for host tests.
 *
 *   wire = COBS(version | type | seq | body | crc_lo | crc_hi) 0x00
 */
#ifndef UBSWARM_FRAMING_H
#define UBSWARM_FRAMING_H

#include <stddef.h>
#include <stdint.h>

#include "../include/protocol.h"

namespace ubs {

const uint8_t kRawMax = UBS_HEADER_LEN + UBS_MAX_BODY + UBS_CRC_LEN;
/* encoded frame plus its delimiter */
const uint8_t kWireMax = UBS_MAX_ENCODED + 1;

uint16_t crc16(const uint8_t* data, size_t len, uint16_t crc = 0xFFFF);

/* COBS-encode len bytes into out (room for len + len/254 + 1); returns the encoded length. */
size_t cobs_encode(const uint8_t* in, size_t len, uint8_t* out);
/* Decode; returns the decoded length, or -1 if the input is not valid COBS. */
int cobs_decode(const uint8_t* in, size_t len, uint8_t* out, size_t out_cap);

struct Frame {
    uint8_t version;
    uint8_t type;
    uint8_t seq;
    uint8_t len;
    uint8_t body[UBS_MAX_BODY];
};

/* Build the wire bytes of one frame into out (kWireMax bytes); returns their count, 0 if body too long. */
size_t encode_frame(uint8_t type, uint8_t seq, const uint8_t* body, size_t len, uint8_t* out);

enum Reject : uint8_t { kRejectNone = 0, kRejectCobs, kRejectShort, kRejectCrc, kRejectVersion, kRejectOversized };

/* Check one encoded frame (no delimiter) and fill f; returns kRejectNone when good. */
Reject decode_frame(const uint8_t* enc, size_t len, Frame& f);

/* Byte-at-a-time decoder; never fails, counts what it rejects, resynchronises at each 0x00. */
class FrameDecoder {
public:
    FrameDecoder();
    /* Feed one byte; true when a good frame was completed (then read frame()). */
    bool feed(uint8_t byte);
    const Frame& frame() const { return frame_; }
    uint32_t frames() const { return frames_; }
    uint32_t rejected() const;
    uint32_t rejected(Reject why) const { return counts_[why]; }
    Reject last_reject() const { return last_; }

private:
    uint8_t buf_[UBS_MAX_ENCODED];
    uint8_t len_;
    bool overflow_;
    Frame frame_;
    uint32_t frames_;
    uint32_t counts_[6];
    Reject last_;
};

}  // namespace ubs

#endif
