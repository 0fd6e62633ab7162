"""Model components: backbones, matchers, hinges, distillation and pose solvers, one class per option."""
