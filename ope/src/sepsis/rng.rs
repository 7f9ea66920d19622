//! MT19937, the generator behind numpy's legacy `RandomState`, reproduced exactly.
//!
//! The reference datasets were drawn with `np.random.seed(n)` (= `init_genrand(n)`) and one
//! `genrand_res53` double per draw; matching the stream bit for bit is what lets a seed
//! regenerate the reference study's episodes. The algorithm is the published one of
//! Matsumoto and Nishimura (1998).

const N: usize = 624;
const M: usize = 397;
const MATRIX_A: u32 = 0x9908_b0df;
const UPPER_MASK: u32 = 0x8000_0000;
const LOWER_MASK: u32 = 0x7fff_ffff;

/// The Mersenne Twister MT19937 state.
#[derive(Clone)]
pub struct Mt19937 {
    mt: [u32; N],
    mti: usize,
    outputs: u64,
}

impl std::fmt::Debug for Mt19937 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mt19937")
            .field("mti", &self.mti)
            .finish_non_exhaustive()
    }
}

impl Mt19937 {
    /// `init_genrand(seed)`: numpy's `np.random.seed(seed)` for a 32-bit integer seed.
    pub fn new(seed: u32) -> Self {
        let mut mt = [0u32; N];
        mt[0] = seed;
        for i in 1..N {
            mt[i] = 1_812_433_253u32
                .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                .wrapping_add(i as u32);
        }
        Mt19937 {
            mt,
            mti: N,
            outputs: 0,
        }
    }

    fn refill(&mut self) {
        let mag = |y: u32| if y & 1 == 0 { 0 } else { MATRIX_A };
        for k in 0..N - M {
            let y = (self.mt[k] & UPPER_MASK) | (self.mt[k + 1] & LOWER_MASK);
            self.mt[k] = self.mt[k + M] ^ (y >> 1) ^ mag(y);
        }
        for k in N - M..N - 1 {
            let y = (self.mt[k] & UPPER_MASK) | (self.mt[k + 1] & LOWER_MASK);
            self.mt[k] = self.mt[k + M - N] ^ (y >> 1) ^ mag(y);
        }
        let y = (self.mt[N - 1] & UPPER_MASK) | (self.mt[0] & LOWER_MASK);
        self.mt[N - 1] = self.mt[M - 1] ^ (y >> 1) ^ mag(y);
        self.mti = 0;
    }

    /// `genrand_int32`: the next 32-bit output.
    pub fn next_u32(&mut self) -> u32 {
        if self.mti >= N {
            self.refill();
        }
        let mut y = self.mt[self.mti];
        self.mti += 1;
        self.outputs += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^= y >> 18;
        y
    }

    /// Number of 32-bit outputs drawn since seeding (two per double): lets tests and benches
    /// account for the stream consumed.
    pub fn outputs(&self) -> u64 {
        self.outputs
    }

    /// `genrand_res53`: a double in `[0, 1)` with 53-bit resolution from two outputs
    /// (numpy's `random_sample`).
    pub fn next_f64(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_published_mt19937_outputs() {
        // The reference implementation's default seed 5489.
        let mut r = Mt19937::new(5489);
        let first: Vec<u32> = (0..5).map(|_| r.next_u32()).collect();
        assert_eq!(
            first,
            [
                3_499_211_612,
                581_869_302,
                3_890_346_734,
                3_586_334_585,
                545_404_204
            ]
        );
        // The 10000th output of the default seed (C++ std::mt19937 conformance value).
        let mut r = Mt19937::new(5489);
        let mut last = 0;
        for _ in 0..10_000 {
            last = r.next_u32();
        }
        assert_eq!(last, 4_123_659_995);
    }

    #[test]
    fn doubles_match_numpy_legacy_seeding() {
        let mut r = Mt19937::new(1);
        let got: Vec<f64> = (0..5).map(|_| r.next_f64()).collect();
        assert_eq!(
            got,
            [
                0.417022004702574,
                0.7203244934421581,
                0.00011437481734488664,
                0.30233257263183977,
                0.14675589081711304
            ]
        );
        let mut r = Mt19937::new(2);
        assert_eq!(r.next_f64(), 0.43599490214200376);
        assert_eq!(r.next_f64(), 0.025926231827891333);
    }
}
