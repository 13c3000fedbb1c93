//! MuJoCo's C library, opened by path (the one the `mujoco` wheel ships and Python has
//! loaded already), and the few functions the native period calls on the bench's own
//! mjModel/mjData. No link-time dependency: the wheel's library is found at run time.
use std::ffi::{CStr, CString};
use std::os::raw::{c_int, c_void};

pub type MjStep = unsafe extern "C" fn(*const c_void, *mut c_void);
pub type MjGetState = unsafe extern "C" fn(*const c_void, *const c_void, *mut f64, c_int);
type MjVersion = unsafe extern "C" fn() -> c_int;

/// mjtState's mjSTATE_TIME (mjtype.h): mj_getState with it writes d->time alone.
pub const MJ_STATE_TIME: c_int = 1;

pub struct Mujoco {
    handle: *mut c_void,
    pub mj_step: MjStep,
    pub mj_get_state: MjGetState,
    pub version: c_int,
}

impl Drop for Mujoco {
    fn drop(&mut self) {
        // SAFETY: a handle from dlopen; the mujoco module's own reference keeps it loaded.
        unsafe { libc::dlclose(self.handle) };
    }
}

fn dlerror_string() -> String {
    // SAFETY: dlerror returns null or a C string valid until the next dl* call.
    unsafe {
        let e = libc::dlerror();
        if e.is_null() { "unknown error".into() } else { CStr::from_ptr(e).to_string_lossy().into_owned() }
    }
}

impl Mujoco {
    /// Open libmujoco at `path`; the error names the path and what was missing.
    pub fn open(path: &str) -> Result<Mujoco, String> {
        let c = CString::new(path).map_err(|_| format!("{path:?}: NUL in libmujoco path"))?;
        // SAFETY: dlopen/dlsym with valid C strings; the symbols' C signatures are mujoco.h's.
        unsafe {
            let h = libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL);
            if h.is_null() {
                return Err(format!("{path}: cannot load libmujoco: {}", dlerror_string()));
            }
            let sym = |name: &CStr| {
                let p = libc::dlsym(h, name.as_ptr());
                if p.is_null() { Err(format!("{path}: no {} in it: {}", name.to_string_lossy(), dlerror_string())) } else { Ok(p) }
            };
            let found = (sym(c"mj_step"), sym(c"mj_getState"), sym(c"mj_version"));
            let (step, get_state, version) = match found {
                (Ok(a), Ok(b), Ok(c)) => (a, b, c),
                (a, b, c) => {
                    libc::dlclose(h);
                    return Err([a.err(), b.err(), c.err()].into_iter().flatten().next().unwrap_or_default());
                }
            };
            let version: MjVersion = std::mem::transmute::<*mut c_void, MjVersion>(version);
            Ok(Mujoco {
                handle: h,
                mj_step: std::mem::transmute::<*mut c_void, MjStep>(step),
                mj_get_state: std::mem::transmute::<*mut c_void, MjGetState>(get_state),
                version: version(),
            })
        }
    }
}
