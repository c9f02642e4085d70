// Body of the `d4100` fuzz target, shared by `fuzz/fuzz_targets/d4100.rs` and this crate's unit
// tests through `include!`, so the harness is compiled, linted and exercised by `cargo test`
// even where cargo-fuzz is not installed. Not a module of the crate.

/// Replays fuzz bytes as USB traffic: decoders must never panic and the row engine must stay
/// within its bounds whatever arrives.
///
/// Input: a stream of operations, each one selector byte followed by its operands:
/// * `0`: an 8-byte setup packet plus, for OUT requests, up to wLength data bytes;
/// * `1`: an endpoint byte, a 16-bit little-endian length, then that many data bytes;
/// * `2`: a register address and a 16-bit big-endian value (a well-formed 0xBA write);
/// * `3`: one byte whose bit 0 drives the external trigger input.
///
/// The whole input is also fed to every reply decoder and to the Intel HEX reader.
fn fuzz_d4100(data: &[u8]) {
    use r3dcgi_firmware_protocols::d4100::{
        decode_control, decode_reset_complete, parse_intel_hex, ArmDataRead, BulkOut,
        ControlRequest, FirmwareRevision, FpgaConfigStatus, Fx2CpuControl, RegisterRead,
        RegisterWrite, RowEngine, Transfer, VendorRequest, FIFO_CAPACITY,
    };

    for window in data.chunks(8).take(64) {
        let _ = RegisterRead { address: 0 }.parse_response(window);
        let _ = FirmwareRevision.parse_response(window);
        let _ = FpgaConfigStatus.parse_response(window);
        let _ = ArmDataRead.parse_response(window);
        let _ = Fx2CpuControl { hold: true }.parse_response(window);
        let _ = decode_reset_complete(window);
    }
    let _ = parse_intel_hex(&String::from_utf8_lossy(data));

    let mut engine = RowEngine::default();
    let mut rest = data;
    for _ in 0..64 {
        let Some((&op, tail)) = rest.split_first() else {
            break;
        };
        rest = tail;
        let transfer: Option<Transfer> = match op % 4 {
            0 => {
                if rest.len() < 8 {
                    break;
                }
                let (setup, tail) = rest.split_at(8);
                let wlen = usize::from(u16::from_le_bytes([setup[6], setup[7]]));
                let out_len = if setup[0] & 0x80 != 0 {
                    0
                } else {
                    wlen.min(tail.len())
                };
                let (stage, tail) = tail.split_at(out_len);
                rest = tail;
                match ControlRequest::from_setup(setup, stage) {
                    Ok(req) => {
                        // What parses must re-encode to the same setup bytes.
                        let again = req.setup_packet().ok();
                        assert_eq!(again.as_ref().map(|s| &s[..]), Some(setup));
                        let _ = decode_control(&req);
                        Some(req.into())
                    }
                    Err(_) => None,
                }
            }
            1 => {
                if rest.len() < 3 {
                    break;
                }
                let (head, tail) = rest.split_at(3);
                let len = usize::from(u16::from_le_bytes([head[1], head[2]]));
                let len = len.min(tail.len());
                let (payload, tail) = tail.split_at(len);
                rest = tail;
                Some(BulkOut::new(head[0], payload.to_vec()).into())
            }
            2 => {
                if rest.len() < 3 {
                    break;
                }
                let (w, tail) = rest.split_at(3);
                rest = tail;
                let value = u16::from_be_bytes([w[1], w[2]]);
                Some(RegisterWrite { address: w[0], value }.to_request().into())
            }
            _ => {
                let Some((&level, tail)) = rest.split_first() else {
                    break;
                };
                rest = tail;
                let _ = engine.set_trigger_input(level & 1 == 1);
                None
            }
        };
        if let Some(t) = transfer {
            if let Ok(Some(reply)) = engine.apply(&t) {
                assert!(reply.len() <= 2, "every modelled reply is at most 2 bytes");
            }
        }
        assert!(engine.fifo_len() <= FIFO_CAPACITY);
    }
}
