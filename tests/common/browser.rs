//! Headless Chromium for the rendering tests: finding the browser, taking a screenshot of a
//! page and counting the pixels of a colour in it. Included by the tests that render
//! (`#[path = "common/browser.rs"] mod browser;`).

use std::path::{Path, PathBuf};
use std::process::Command;

/// The installed Chromium, if any.
pub fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"].iter().find_map(|b| {
        let out = Command::new("sh").arg("-c").arg(format!("command -v {b}")).output().ok()?;
        let p = String::from_utf8_lossy(&out.stdout).trim().to_owned();
        (out.status.success() && !p.is_empty()).then(|| PathBuf::from(p))
    })
}

/// A decoded screenshot: 8-bit RGB or RGBA pixels, row by row.
pub struct Screenshot {
    pub width: u32,
    pub height: u32,
    channels: usize,
    pixels: Vec<u8>,
}

impl Screenshot {
    /// Pixels in rows `rows` (all rows: `0..height`) whose colour satisfies `matches`.
    pub fn count(&self, rows: std::ops::Range<u32>, matches: impl Fn([u8; 3]) -> bool) -> usize {
        let (w, c, p) = (self.width, self.channels, &self.pixels);
        rows.flat_map(|y| (0..w).map(move |x| (y * w + x) as usize * c)).filter(|&i| matches([p[i], p[i + 1], p[i + 2]])).count()
    }
}

/// Within 24 levels of `rgb` in every channel.
pub fn near(rgb: [u8; 3]) -> impl Fn([u8; 3]) -> bool {
    move |p| (0..3).all(|c| (i32::from(p[c]) - i32::from(rgb[c])).abs() <= 24)
}

/// Screenshot `page` at `width` × `height` into `png` (the browser's profile in `profile`), and
/// decode it. Panics with the browser's output when it fails: a test that renders needs it.
pub fn screenshot(browser: &Path, page: &Path, (width, height): (u32, u32), profile: &Path, png: &Path) -> Screenshot {
    let out = Command::new("timeout")
        .arg("120")
        .arg(browser)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-dev-shm-usage", "--hide-scrollbars"])
        .arg(format!("--window-size={width},{height}"))
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", png.display()))
        .arg(format!("file://{}", page.canonicalize().expect("page path").display()))
        .output()
        .expect("chromium starts");
    assert!(out.status.success(), "chromium failed: {}", String::from_utf8_lossy(&out.stderr));
    let mut reader = png::Decoder::new(std::fs::File::open(png).expect("screenshot written")).read_info().expect("a PNG");
    let mut pixels = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut pixels).expect("a frame");
    let channels = match info.color_type {
        png::ColorType::Rgba => 4,
        png::ColorType::Rgb => 3,
        other => panic!("unexpected screenshot colour type {other:?}"),
    };
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    pixels.truncate(info.buffer_size());
    Screenshot { width: info.width, height: info.height, channels, pixels }
}
