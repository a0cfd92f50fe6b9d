//! The user queries of one stream and its frame clock, kept the same way by
//! every method's tracker (Track-On, Track-On2, zero-shot): queries are
//! added for a start frame not in the past, each frame is checked against
//! the first one's size, and a frame starts the queries whose start frame
//! it is, in the order they were added.

use super::tracker::{EngineError, TrackedPoint};
use trackon_kernels::scratch::Buf;

/// A user query before and after it starts.
#[derive(Clone, Copy, Debug)]
pub(crate) struct UserQuery {
    /// Start frame.
    pub t: usize,
    /// Raw pixel `(x, y)`.
    pub xy: [f32; 2],
    /// The tracker's row for it once started (what the row indexes is the
    /// tracker's own: its ring rows, its feature rows).
    pub row: Option<usize>,
}

/// The user queries of a stream, the next frame's index and the first
/// frame's size.
#[derive(Clone, Debug, Default)]
pub(crate) struct StreamQueries {
    users: Vec<UserQuery>,
    next_frame: usize,
    frame_wh: Option<(usize, usize)>,
}

impl StreamQueries {
    /// No query, frame 0 next.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a query starting at frame `t` (not before the next frame) at raw
    /// pixel `(x, y)` (finite); returns its index.
    pub fn add(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError> {
        EngineError::check_query(t, self.next_frame, x, y)?;
        self.users.push(UserQuery {
            t,
            xy: [x, y],
            row: None,
        });
        Ok(self.users.len() - 1)
    }

    /// Index of the next frame.
    pub fn next_frame(&self) -> usize {
        self.next_frame
    }

    /// Number of user queries added.
    pub fn len(&self) -> usize {
        self.users.len()
    }

    /// Checks the next frame's pixel buffer (`rgb_len` bytes of a
    /// `width × height` RGB frame, the first frame's size) and advances the
    /// clock; returns the frame's index and the queries it starts, in the
    /// order added. A frame that fails the check is not counted.
    pub fn begin_frame(
        &mut self,
        rgb_len: usize,
        width: usize,
        height: usize,
    ) -> Result<(usize, Buf<usize>), EngineError> {
        let t = self.next_frame;
        EngineError::check_frame(t, &mut self.frame_wh, rgb_len, width, height)?;
        let starting = (0..self.users.len())
            .filter(|&i| self.users[i].t == t && self.users[i].row.is_none())
            .collect();
        self.next_frame += 1;
        Ok((t, starting))
    }

    /// Query `i`.
    pub fn get(&self, i: usize) -> &UserQuery {
        &self.users[i]
    }

    /// Records that query `i` started as the tracker's row `row`.
    pub fn start(&mut self, i: usize, row: usize) {
        debug_assert!(self.users[i].row.is_none(), "query {i} started twice");
        self.users[i].row = Some(row);
    }

    /// The queries in the order added.
    pub fn iter(&self) -> std::slice::Iter<'_, UserQuery> {
        self.users.iter()
    }

    /// A frame's result before any query has a point: `None` for each.
    pub fn no_points(&self) -> Vec<Option<TrackedPoint>> {
        vec![None; self.users.len()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_start_their_queries_in_the_order_added() {
        let mut q = StreamQueries::new();
        assert_eq!(q.add(1, 1.0, 2.0).unwrap(), 0);
        assert_eq!(q.add(0, 3.0, 4.0).unwrap(), 1);
        assert_eq!(q.add(1, 5.0, 6.0).unwrap(), 2);
        let (t, s) = q.begin_frame(2 * 2 * 3, 2, 2).unwrap();
        assert_eq!((t, &s[..]), (0, &[1][..]));
        q.start(1, 0);
        let (t, s) = q.begin_frame(2 * 2 * 3, 2, 2).unwrap();
        assert_eq!((t, &s[..]), (1, &[0, 2][..]));
        q.start(0, 1);
        q.start(2, 2);
        assert_eq!(q.next_frame(), 2);
        let rows: Vec<_> = q.iter().map(|u| u.row).collect();
        assert_eq!(rows, [Some(1), Some(0), Some(2)]);
        assert_eq!(q.get(2).xy, [5.0, 6.0]);
        assert_eq!(q.no_points(), vec![None; 3]);
    }

    #[test]
    fn bad_frames_and_queries_are_refused_without_advancing() {
        let mut q = StreamQueries::new();
        q.begin_frame(4 * 3 * 3, 4, 3).unwrap();
        // wrong buffer length, then another size than the first frame's
        assert!(matches!(
            q.begin_frame(10, 4, 3),
            Err(EngineError::FrameBuffer { frame: 1, .. })
        ));
        assert!(matches!(
            q.begin_frame(3 * 3 * 3, 3, 3),
            Err(EngineError::FrameSize { frame: 1, .. })
        ));
        assert_eq!(q.next_frame(), 1);
        assert!(matches!(
            q.add(0, 1.0, 1.0),
            Err(EngineError::QueryInPast { t: 0, next: 1 })
        ));
        assert!(matches!(
            q.add(1, f32::NAN, 1.0),
            Err(EngineError::QueryNotFinite)
        ));
        assert_eq!(q.len(), 0);
        assert_eq!(q.add(1, 0.0, 0.0).unwrap(), 0);
    }
}
