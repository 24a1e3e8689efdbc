//! Each parameter's gradient, written once by a hand-written backward ([`super::backprop`]) and read by Adam
//! ([`super::nets::Adam`]).

use std::collections::HashMap;

use candle_core::{TensorId, Var};

/// Each parameter's gradient, by parameter.
#[derive(Default)]
pub struct Grads(HashMap<TensorId, Vec<f32>>);

impl Grads {
    pub fn new() -> Grads {
        Grads::default()
    }

    /// Adds `g` to the parameter's gradient (the first one is taken as it is).
    pub fn add(&mut self, var: &Var, g: Vec<f32>) {
        self.add_by_id(var.as_tensor().id(), g);
    }

    /// Adds every gradient of `other`.
    pub fn merge(&mut self, other: Grads) {
        for (id, g) in other.0 {
            self.add_by_id(id, g);
        }
    }

    fn add_by_id(&mut self, id: TensorId, g: Vec<f32>) {
        match self.0.entry(id) {
            std::collections::hash_map::Entry::Occupied(mut e) => e.get_mut().iter_mut().zip(&g).for_each(|(s, v)| *s += v),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(g);
            }
        }
    }

    pub fn get(&self, var: &Var) -> Option<&[f32]> {
        self.0.get(&var.as_tensor().id()).map(Vec::as_slice)
    }
}
