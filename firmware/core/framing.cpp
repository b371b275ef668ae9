#include "framing.h"

#include <string.h>

namespace ubs {

uint16_t crc16(const uint8_t* data, size_t len, uint16_t crc) {
    for (size_t i = 0; i < len; ++i) {
        crc ^= (uint16_t)data[i] << 8;
        for (uint8_t b = 0; b < 8; ++b) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t cobs_encode(const uint8_t* in, size_t len, uint8_t* out) {
    size_t code_at = 0, n = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; ++i) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = n++;
            code = 1;
            continue;
        }
        out[n++] = in[i];
        if (++code == 0xFF) {
            out[code_at] = code;
            code_at = n++;
            code = 1;
        }
    }
    out[code_at] = code;
    return n;
}

int cobs_decode(const uint8_t* in, size_t len, uint8_t* out, size_t out_cap) {
    size_t i = 0, n = 0;
    while (i < len) {
        uint8_t code = in[i];
        if (code == 0 || i + code > len) return -1;
        for (size_t k = i + 1; k < i + code; ++k) {
            if (in[k] == 0 || n >= out_cap) return -1;
            out[n++] = in[k];
        }
        i += code;
        if (code != 0xFF && i < len) {
            if (n >= out_cap) return -1;
            out[n++] = 0;
        }
    }
    return (int)n;
}

size_t encode_frame(uint8_t type, uint8_t seq, const uint8_t* body, size_t len, uint8_t* out) {
    if (len > UBS_MAX_BODY) return 0;
    uint8_t raw[kRawMax];
    raw[0] = UBS_VERSION;
    raw[1] = type;
    raw[2] = seq;
    if (len) memcpy(raw + UBS_HEADER_LEN, body, len);
    uint16_t crc = crc16(raw, UBS_HEADER_LEN + len);
    raw[UBS_HEADER_LEN + len] = (uint8_t)(crc & 0xFF);
    raw[UBS_HEADER_LEN + len + 1] = (uint8_t)(crc >> 8);
    size_t n = cobs_encode(raw, UBS_HEADER_LEN + len + UBS_CRC_LEN, out);
    out[n++] = 0;
    return n;
}

Reject decode_frame(const uint8_t* enc, size_t len, Frame& f) {
    if (len > UBS_MAX_ENCODED) return kRejectOversized;
    uint8_t raw[UBS_MAX_ENCODED];
    int n = cobs_decode(enc, len, raw, sizeof raw);
    if (n < 0) return kRejectCobs;
    if (n < (int)(UBS_HEADER_LEN + UBS_CRC_LEN)) return kRejectShort;
    if (n > (int)kRawMax) return kRejectOversized;
    uint16_t got = (uint16_t)(raw[n - 2] | (raw[n - 1] << 8));
    if (got != crc16(raw, (size_t)n - 2)) return kRejectCrc;
    if (raw[0] != UBS_VERSION) return kRejectVersion;
    f.version = raw[0];
    f.type = raw[1];
    f.seq = raw[2];
    f.len = (uint8_t)(n - UBS_HEADER_LEN - UBS_CRC_LEN);
    memcpy(f.body, raw + UBS_HEADER_LEN, f.len);
    return kRejectNone;
}

FrameDecoder::FrameDecoder() : len_(0), overflow_(false), frames_(0), last_(kRejectNone) {
    memset(counts_, 0, sizeof counts_);
    memset(&frame_, 0, sizeof frame_);
}

uint32_t FrameDecoder::rejected() const {
    uint32_t total = 0;
    for (uint8_t i = 1; i < 6; ++i) total += counts_[i];
    return total;
}

bool FrameDecoder::feed(uint8_t byte) {
    if (byte != 0) {
        if (overflow_) return false;
        if (len_ >= UBS_MAX_ENCODED) {
            overflow_ = true;
            len_ = 0;
            return false;
        }
        buf_[len_++] = byte;
        return false;
    }
    Reject why = kRejectNone;
    if (overflow_) {
        why = kRejectOversized;
    } else if (len_ == 0) {
        return false;  // an empty frame: a line flush, not an error
    } else {
        why = decode_frame(buf_, len_, frame_);
    }
    overflow_ = false;
    len_ = 0;
    if (why == kRejectNone) {
        ++frames_;
        return true;
    }
    ++counts_[why];
    last_ = why;
    return false;
}

}  // namespace ubs
