//! Parameter ids that survive a checkpoint.
//!
//! burn keys an optimiser's state (Adam's moments) by [`ParamId`], which it draws at random
//! when a module is built, and safetensors files carry no ids: a model rebuilt from a
//! checkpoint gets new ids, its saved optimiser state matches none of them, and Adam would
//! silently restart from zero moments on every resume. Ids derived from each parameter's path
//! in the module tree are the same in every process that builds the same module.

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::tensor::{Bool, Int, Tensor};

struct PathIds {
    domain: &'static str,
    path: Vec<String>,
}

impl PathIds {
    fn id(&self) -> ParamId {
        // FNV-1a over "domain/a.b.c": stable across processes and builds, unlike std's hasher.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        eat(self.domain.as_bytes());
        eat(b"/");
        eat(self.path.join(".").as_bytes());
        ParamId::from(h)
    }
}

impl ModuleMapper for PathIds {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.id = self.id();
        param
    }

    fn map_int<const D: usize>(
        &mut self,
        mut param: Param<Tensor<D, Int>>,
    ) -> Param<Tensor<D, Int>> {
        param.id = self.id();
        param
    }

    fn map_bool<const D: usize>(
        &mut self,
        mut param: Param<Tensor<D, Bool>>,
    ) -> Param<Tensor<D, Bool>> {
        param.id = self.id();
        param
    }
}

/// `module` with every parameter's id derived from `domain` and the parameter's path.
pub fn stable_param_ids<M: Module>(module: M, domain: &'static str) -> M {
    module.map(&mut PathIds {
        domain,
        path: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::ModuleVisitor;
    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    #[derive(Module, Debug)]
    struct Two {
        a: burn::nn::Linear,
        b: burn::nn::Linear,
    }

    struct Ids(Vec<ParamId>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.id);
        }
    }

    fn ids(m: &Two) -> Vec<ParamId> {
        let mut v = Ids(Vec::new());
        m.visit(&mut v);
        v.0
    }

    #[test]
    fn ids_are_unique_and_the_same_for_every_build() {
        let device = Device::flex();
        let build = || Two {
            a: LinearConfig::new(3, 4).init(&device),
            b: LinearConfig::new(3, 4).init(&device),
        };
        let (x, y) = (build(), build());
        assert_ne!(ids(&x), ids(&y), "burn draws ids at random");
        let (x, y) = (stable_param_ids(x, "m"), stable_param_ids(y, "m"));
        let got = ids(&x);
        assert_eq!(got, ids(&y));
        let unique: std::collections::HashSet<_> = got.iter().collect();
        assert_eq!(unique.len(), 4, "weight and bias of two layers");
        assert_ne!(got, ids(&stable_param_ids(y, "other")));
    }
}
