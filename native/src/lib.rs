//! hil_core: the native parts of the bench's control period.
use pyo3::prelude::*;

mod canclient;
mod dronecan;
mod floor;
mod hub;
mod mavlink;
mod mj;
mod pacer;
mod plant;
mod recorder;
mod sitl;
mod wait;

#[pymodule]
fn hil_core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    canclient::register(m)?;
    dronecan::register(m)?;
    floor::register(m)?;
    hub::register(m)?;
    mavlink::register(m)?;
    pacer::register(m)?;
    plant::register(m)?;
    recorder::register(m)?;
    sitl::register(m)?;
    wait::register(m)?;
    Ok(())
}
