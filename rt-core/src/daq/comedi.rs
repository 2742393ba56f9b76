//! The comedi backend (feature `comedi`): a [`Daq`] on Linux comedi through libcomedi, for the
//! report's NI PCI-6024E (`ni_pcimio`): analog inputs on the ±5 V range, both analog outputs, the
//! encoder on a general-purpose counter set to X4 quadrature with hardware up/down counting (see
//! HARDWARE.md for the wiring and the E-series counter's caveat), and the hardware safety lines on
//! the digital I/O subdevice (2: DIO0–7), the E-STOP chain as an input and the valves' power
//! enable as an output (`comedi_dio_config`, `comedi_dio_read`, `comedi_dio_write`).
//!
//! The few libcomedi functions used are declared here by hand; `build.rs` links `libcomedi` only when
//! the feature is on. Reads and writes are `comedi_data_read`/`comedi_data_write` and
//! `comedi_dio_read`/`comedi_dio_write`: one ioctl each, no allocation, no lock in this process.

use std::ffi::{CStr, CString, c_char, c_double, c_int, c_uint};
use std::path::Path;

use super::{AnalogRange, Daq, DaqError, DaqFault, Direction};
use crate::rigfile::ChannelAddr;

#[repr(C)]
struct ComediT {
    _private: [u8; 0],
}

#[repr(C)]
struct ComediRange {
    min: c_double,
    max: c_double,
    unit: c_uint,
}

type Lsampl = c_uint;

unsafe extern "C" {
    fn comedi_open(path: *const c_char) -> *mut ComediT;
    fn comedi_close(it: *mut ComediT) -> c_int;
    fn comedi_errno() -> c_int;
    fn comedi_strerror(errnum: c_int) -> *const c_char;
    fn comedi_get_maxdata(it: *mut ComediT, subdevice: c_uint, chan: c_uint) -> Lsampl;
    fn comedi_find_range(
        it: *mut ComediT,
        subd: c_uint,
        chan: c_uint,
        unit: c_uint,
        min: c_double,
        max: c_double,
    ) -> c_int;
    fn comedi_get_range(it: *mut ComediT, subdevice: c_uint, chan: c_uint, range: c_uint) -> *mut ComediRange;
    fn comedi_data_read(
        it: *mut ComediT,
        subd: c_uint,
        chan: c_uint,
        range: c_uint,
        aref: c_uint,
        data: *mut Lsampl,
    ) -> c_int;
    fn comedi_data_write(
        it: *mut ComediT,
        subd: c_uint,
        chan: c_uint,
        range: c_uint,
        aref: c_uint,
        data: Lsampl,
    ) -> c_int;
    fn comedi_reset(it: *mut ComediT, subdevice: c_uint) -> c_int;
    fn comedi_set_gate_source(
        it: *mut ComediT,
        subd: c_uint,
        chan: c_uint,
        gate_index: c_uint,
        source: c_uint,
    ) -> c_int;
    fn comedi_set_counter_mode(it: *mut ComediT, subd: c_uint, chan: c_uint, mode_bits: c_uint) -> c_int;
    fn comedi_arm(it: *mut ComediT, subdevice: c_uint, source: c_uint) -> c_int;
    fn comedi_get_subdevice_type(it: *mut ComediT, subdevice: c_uint) -> c_int;
    fn comedi_get_n_channels(it: *mut ComediT, subdevice: c_uint) -> c_int;
    fn comedi_dio_config(it: *mut ComediT, subd: c_uint, chan: c_uint, dir: c_uint) -> c_int;
    fn comedi_dio_read(it: *mut ComediT, subd: c_uint, chan: c_uint, bit: *mut c_uint) -> c_int;
    fn comedi_dio_write(it: *mut ComediT, subd: c_uint, chan: c_uint, bit: c_uint) -> c_int;
}

// From comedi.h.
const AREF_GROUND: c_uint = 0x00;
const AREF_COMMON: c_uint = 0x01;
const AREF_DIFF: c_uint = 0x02;
const UNIT_VOLT: c_uint = 0;
const NI_GPCT_DISABLED_GATE_SELECT: c_uint = 0x8000;
const NI_GPCT_COUNTING_MODE_QUADRATURE_X4_BITS: c_uint = 0x3 << 16;
const NI_GPCT_COUNTING_DIRECTION_HW_UP_DOWN_BITS: c_uint = 0x2 << 24;
const NI_GPCT_ARM_IMMEDIATE: c_uint = 0x0;
const COMEDI_INPUT: c_uint = 0;
const COMEDI_OUTPUT: c_uint = 1;
/// `enum comedi_subdevice_type`: digital input, digital output, digital input/output.
const COMEDI_SUBD_DI: c_int = 3;
const COMEDI_SUBD_DO: c_int = 4;
const COMEDI_SUBD_DIO: c_int = 5;
/// The NI counters are 24 bits wide.
const COUNTER_BITS: u32 = 24;

fn last_error() -> String {
    // SAFETY: comedi_strerror returns a pointer to a static string for any error number.
    unsafe {
        let text = comedi_strerror(comedi_errno());
        if text.is_null() { "unknown comedi error".into() } else { CStr::from_ptr(text).to_string_lossy().into_owned() }
    }
}

/// An open comedi device.
pub struct ComediBoard {
    it: *mut ComediT,
    analog_reference: c_uint,
}

// SAFETY: the handle is used by one thread at a time (the board moves to the loop thread with its
// rig); libcomedi keeps no thread-local state for a device.
unsafe impl Send for ComediBoard {}

impl ComediBoard {
    /// Opens `device` (`/dev/comedi0`, set up with `comedi_config /dev/comedi0 ni_pcimio`).
    pub fn open(device: &Path, analog_reference: &str) -> Result<ComediBoard, DaqError> {
        let path = CString::new(device.as_os_str().as_encoded_bytes())
            .map_err(|_| DaqError::new("daq.device", "contains a NUL byte"))?;
        let analog_reference = match analog_reference {
            "ground" => AREF_GROUND,
            "common" => AREF_COMMON,
            _ => AREF_DIFF,
        };
        // SAFETY: a valid NUL-terminated path; the result is checked for NULL.
        let it = unsafe { comedi_open(path.as_ptr()) };
        if it.is_null() {
            return Err(DaqError::new(
                "daq.device",
                format!(
                    "cannot open {}: {} (is the board configured: comedi_config {} ni_pcimio?)",
                    device.display(),
                    last_error(),
                    device.display()
                ),
            ));
        }
        Ok(ComediBoard { it, analog_reference })
    }
}

impl Drop for ComediBoard {
    fn drop(&mut self) {
        // SAFETY: `it` came from comedi_open and is closed once.
        unsafe {
            comedi_close(self.it);
        }
    }
}

impl Daq for ComediBoard {
    fn kind(&self) -> &'static str {
        "comedi"
    }

    fn configure_encoder(&mut self, c: ChannelAddr) -> Result<(), DaqError> {
        let fail = |what: &str| DaqError::new("encoder", format!("{what} on {c} failed: {}", last_error()));
        // SAFETY: a valid handle; every call is checked (the gate calls as the comedi demo does).
        unsafe {
            if comedi_reset(self.it, c.subdevice) < 0 {
                return Err(fail("resetting the counter"));
            }
            // Count from 0: the counter itself, then its load registers A and B (channels 0, 1, 2).
            for chan in 0..3 {
                if comedi_data_write(self.it, c.subdevice, chan, 0, 0, 0) < 0 {
                    return Err(fail("loading the counter"));
                }
            }
            let _ = comedi_set_gate_source(self.it, c.subdevice, c.channel, 0, NI_GPCT_DISABLED_GATE_SELECT);
            let _ = comedi_set_gate_source(self.it, c.subdevice, c.channel, 1, NI_GPCT_DISABLED_GATE_SELECT);
            let mode = NI_GPCT_COUNTING_MODE_QUADRATURE_X4_BITS | NI_GPCT_COUNTING_DIRECTION_HW_UP_DOWN_BITS;
            if comedi_set_counter_mode(self.it, c.subdevice, c.channel, mode) < 0 {
                return Err(fail("setting quadrature mode"));
            }
            if comedi_arm(self.it, c.subdevice, NI_GPCT_ARM_IMMEDIATE) < 0 {
                return Err(fail("arming the counter"));
            }
        }
        Ok(())
    }

    fn analog_range(
        &mut self,
        c: ChannelAddr,
        direction: Direction,
        want_v: (f64, f64),
    ) -> Result<AnalogRange, DaqError> {
        let _ = direction;
        // SAFETY: a valid handle; the range pointer is checked for NULL and read at once.
        unsafe {
            let index = comedi_find_range(self.it, c.subdevice, c.channel, UNIT_VOLT, want_v.0, want_v.1);
            if index < 0 {
                return Err(DaqError::new(
                    "range_v",
                    format!("= {want_v:?}: {c} has no such range ({})", last_error()),
                ));
            }
            let index = index as c_uint;
            let range = comedi_get_range(self.it, c.subdevice, c.channel, index);
            if range.is_null() {
                return Err(DaqError::new("range_v", format!("reading range {index} of {c}: {}", last_error())));
            }
            let (min_v, max_v) = ((*range).min, (*range).max);
            if (min_v, max_v) != want_v {
                return Err(DaqError::new(
                    "range_v",
                    format!("= {want_v:?}: the nearest range of {c} is [{min_v}, {max_v}]; give it exactly"),
                ));
            }
            let max_code = comedi_get_maxdata(self.it, c.subdevice, c.channel);
            if max_code == 0 {
                return Err(DaqError::new("channel", format!("{c}: {}", last_error())));
            }
            Ok(AnalogRange { index, min_v, max_v, max_code })
        }
    }

    fn configure_digital(&mut self, c: ChannelAddr, direction: Direction) -> Result<(), DaqError> {
        // SAFETY: a valid handle; every call is checked.
        unsafe {
            let kind = comedi_get_subdevice_type(self.it, c.subdevice);
            let fits = match direction {
                Direction::Input => kind == COMEDI_SUBD_DIO || kind == COMEDI_SUBD_DI,
                Direction::Output => kind == COMEDI_SUBD_DIO || kind == COMEDI_SUBD_DO,
            };
            if !fits {
                let what = if direction == Direction::Input { "input" } else { "output" };
                return Err(DaqError::new(
                    "channel",
                    format!("{c} is not a digital {what} (the PCI-6024E's DIO0–7 are subdevice 2 on ni_pcimio)"),
                ));
            }
            let channels = comedi_get_n_channels(self.it, c.subdevice);
            if channels >= 0 && c.channel >= channels as c_uint {
                return Err(DaqError::new("channel", format!("{c}: the subdevice has {channels} lines")));
            }
            if kind == COMEDI_SUBD_DIO {
                let dir = if direction == Direction::Input { COMEDI_INPUT } else { COMEDI_OUTPUT };
                if comedi_dio_config(self.it, c.subdevice, c.channel, dir) < 0 {
                    return Err(DaqError::new("channel", format!("setting {c}'s direction failed: {}", last_error())));
                }
            }
        }
        Ok(())
    }

    #[inline]
    fn read_digital(&mut self, c: ChannelAddr) -> Result<bool, DaqFault> {
        let mut bit: c_uint = 0;
        // SAFETY: a valid handle and a pointer to a local.
        if unsafe { comedi_dio_read(self.it, c.subdevice, c.channel, &mut bit) } < 0 {
            return Err(DaqFault::Read);
        }
        Ok(bit != 0)
    }

    #[inline]
    fn write_digital(&mut self, c: ChannelAddr, high: bool) -> Result<(), DaqFault> {
        // SAFETY: a valid handle.
        let written = unsafe { comedi_dio_write(self.it, c.subdevice, c.channel, c_uint::from(high)) };
        if written < 0 { Err(DaqFault::Write) } else { Ok(()) }
    }

    #[inline]
    fn read_counter(&mut self, c: ChannelAddr) -> Result<i64, DaqFault> {
        let mut data: Lsampl = 0;
        // SAFETY: a valid handle and a pointer to a local.
        if unsafe { comedi_data_read(self.it, c.subdevice, c.channel, 0, 0, &mut data) } < 0 {
            return Err(DaqFault::Read);
        }
        Ok(sign_extend(data, COUNTER_BITS))
    }

    #[inline]
    fn read_analog(&mut self, c: ChannelAddr, range: &AnalogRange) -> Result<u32, DaqFault> {
        let mut data: Lsampl = 0;
        // SAFETY: a valid handle and a pointer to a local.
        let read =
            unsafe { comedi_data_read(self.it, c.subdevice, c.channel, range.index, self.analog_reference, &mut data) };
        if read < 0 { Err(DaqFault::Read) } else { Ok(data) }
    }

    #[inline]
    fn write_analog(&mut self, c: ChannelAddr, range: &AnalogRange, code: u32) -> Result<(), DaqFault> {
        // SAFETY: a valid handle.
        let written = unsafe { comedi_data_write(self.it, c.subdevice, c.channel, range.index, AREF_GROUND, code) };
        if written < 0 { Err(DaqFault::Write) } else { Ok(()) }
    }
}

/// A `bits`-wide two's-complement count as a signed number.
fn sign_extend(raw: u32, bits: u32) -> i64 {
    let modulus = 1i64 << bits;
    let value = i64::from(raw) & (modulus - 1);
    if value >= modulus / 2 { value - modulus } else { value }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_are_sign_extended_from_24_bits() {
        assert_eq!(sign_extend(0, 24), 0);
        assert_eq!(sign_extend(10_000, 24), 10_000);
        assert_eq!(sign_extend(0xFF_FFFF, 24), -1);
        assert_eq!(sign_extend(0xFF_D8F0, 24), -10_000);
    }

    #[test]
    fn a_missing_device_is_refused_naming_the_key() {
        let Err(e) = ComediBoard::open(Path::new("/dev/comedi-none-here"), "diff") else { panic!("opened") };
        assert_eq!(e.key, "daq.device");
        assert!(e.message.contains("/dev/comedi-none-here"), "{e}");
    }
}
