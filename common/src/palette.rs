//! One colour per robot, the same in the Rerun recording and in the PNG plots (matplotlib's
//! "tab10" without its greys and olives, which vanish on white and on the viewer's dark grey).

/// The colours, cycled by id.
pub const ROBOT_COLORS: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

/// Robot `id`'s colour as RGB.
pub fn robot_rgb(id: u32) -> [u8; 3] {
    ROBOT_COLORS[id as usize % ROBOT_COLORS.len()]
}
