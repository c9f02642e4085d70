//! The USB transfers a driver needs, behind a trait, so that a byte-level emulator can stand in
//! for libusb and the real driver code runs in CI.

use crate::error::ErrorKind;
use std::time::Duration;

/// Errors of a USB transfer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UsbError {
    /// The device is gone (unplugged, or the handle was lost).
    #[error("USB device disconnected")]
    NoDevice,
    /// The transfer did not complete in time.
    #[error("USB transfer timed out")]
    Timeout,
    /// The endpoint stalled (the device refused the request).
    #[error("USB endpoint stalled")]
    Stall,
    /// The operating system refused access.
    #[error("USB access denied: {0}")]
    Access(String),
    /// The device is claimed by another program or driver.
    #[error("USB device busy: {0}")]
    Busy(String),
    /// The device answered with fewer or more bytes than the protocol allows.
    #[error("USB transfer length {actual}, expected {expected}")]
    Length {
        /// Bytes the protocol expects.
        expected: usize,
        /// Bytes transferred.
        actual: usize,
    },
    /// Anything else libusb reports.
    #[error("USB error: {0}")]
    Other(String),
}

impl UsbError {
    /// The class of the failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            UsbError::NoDevice => ErrorKind::Disconnected,
            UsbError::Timeout => ErrorKind::Timeout,
            UsbError::Stall | UsbError::Length { .. } => ErrorKind::Protocol,
            UsbError::Access(_) | UsbError::Busy(_) | UsbError::Other(_) => ErrorKind::Device,
        }
    }
}

impl From<rusb::Error> for UsbError {
    fn from(e: rusb::Error) -> Self {
        match e {
            rusb::Error::NoDevice => UsbError::NoDevice,
            rusb::Error::Timeout => UsbError::Timeout,
            rusb::Error::Pipe => UsbError::Stall,
            rusb::Error::Access => UsbError::Access(crate::discovery::usb_open_reason(e)),
            rusb::Error::Busy => UsbError::Busy(crate::discovery::usb_open_reason(e)),
            other => UsbError::Other(other.to_string()),
        }
    }
}

/// The transfers of one open USB device. Blocking: async drivers call it from a blocking task.
pub trait UsbTransport: Send {
    /// A control transfer from the device; returns the bytes read into `buf`.
    fn control_in(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError>;
    /// A control transfer to the device; returns the bytes written.
    fn control_out(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError>;
    /// A bulk transfer to `endpoint`; returns the bytes written.
    fn bulk_out(&mut self, endpoint: u8, data: &[u8], timeout: Duration)
        -> Result<usize, UsbError>;
    /// A bulk transfer from `endpoint`; returns the bytes read into `buf`.
    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError>;
}

/// A real device opened through libusb.
pub struct RusbTransport {
    handle: rusb::DeviceHandle<rusb::Context>,
}

impl RusbTransport {
    /// Opens the first device with `vid:pid` (and `serial`, if given) and claims interface 0.
    pub fn open(vid: u16, pid: u16, serial: Option<&str>) -> Result<Self, UsbError> {
        let ctx = rusb::Context::new()?;
        let devices = rusb::UsbContext::devices(&ctx)?;
        for dev in devices.iter() {
            let Ok(desc) = dev.device_descriptor() else {
                continue;
            };
            if desc.vendor_id() != vid || desc.product_id() != pid {
                continue;
            }
            let handle = dev.open()?;
            if let Some(want) = serial {
                let got = handle
                    .read_serial_number_string_ascii(&desc)
                    .unwrap_or_default();
                if got != want {
                    continue;
                }
            }
            // The kernel has no driver for the D4100, but a stale claim by another program shows
            // up here as Busy, which is the message the operator needs.
            let _ = handle.set_auto_detach_kernel_driver(true);
            handle.claim_interface(0)?;
            return Ok(Self { handle });
        }
        Err(UsbError::NoDevice)
    }
}

impl UsbTransport for RusbTransport {
    fn control_in(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        Ok(self
            .handle
            .read_control(request_type, request, value, index, buf, timeout)?)
    }

    fn control_out(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        Ok(self
            .handle
            .write_control(request_type, request, value, index, data, timeout)?)
    }

    fn bulk_out(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        Ok(self.handle.write_bulk(endpoint, data, timeout)?)
    }

    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        Ok(self.handle.read_bulk(endpoint, buf, timeout)?)
    }
}

/// One transfer as seen on the wire, for traces.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireEvent {
    /// A control transfer in (request, value, index, bytes read).
    ControlIn {
        /// bRequest.
        request: u8,
        /// wValue.
        value: u16,
        /// wIndex.
        index: u16,
        /// Bytes read.
        len: usize,
    },
    /// A control transfer out (request, value, index, data).
    ControlOut {
        /// bRequest.
        request: u8,
        /// wValue.
        value: u16,
        /// wIndex.
        index: u16,
        /// Data sent.
        data: Vec<u8>,
    },
    /// A bulk transfer out (endpoint, bytes).
    BulkOut {
        /// Endpoint address.
        endpoint: u8,
        /// Bytes sent.
        len: usize,
    },
    /// A bulk transfer in (endpoint, bytes).
    BulkIn {
        /// Endpoint address.
        endpoint: u8,
        /// Bytes read.
        len: usize,
    },
}

/// Wraps a transport and records every transfer that succeeded, so tests and benchmarks can
/// count what a driver put on the wire.
pub struct TracingTransport<T> {
    inner: T,
    trace: std::sync::Arc<std::sync::Mutex<Vec<WireEvent>>>,
}

impl<T: UsbTransport> TracingTransport<T> {
    /// Wraps `inner`; the returned handle reads the trace while the driver owns the transport.
    pub fn new(inner: T) -> (Self, std::sync::Arc<std::sync::Mutex<Vec<WireEvent>>>) {
        let trace = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        (
            Self {
                inner,
                trace: trace.clone(),
            },
            trace,
        )
    }

    fn record(&self, e: WireEvent) {
        self.trace.lock().unwrap_or_else(|p| p.into_inner()).push(e);
    }
}

impl<T: UsbTransport> UsbTransport for TracingTransport<T> {
    fn control_in(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let n = self
            .inner
            .control_in(request_type, request, value, index, buf, timeout)?;
        self.record(WireEvent::ControlIn {
            request,
            value,
            index,
            len: n,
        });
        Ok(n)
    }

    fn control_out(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let n = self
            .inner
            .control_out(request_type, request, value, index, data, timeout)?;
        self.record(WireEvent::ControlOut {
            request,
            value,
            index,
            data: data.to_vec(),
        });
        Ok(n)
    }

    fn bulk_out(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let n = self.inner.bulk_out(endpoint, data, timeout)?;
        self.record(WireEvent::BulkOut { endpoint, len: n });
        Ok(n)
    }

    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let n = self.inner.bulk_in(endpoint, buf, timeout)?;
        self.record(WireEvent::BulkIn { endpoint, len: n });
        Ok(n)
    }
}
