//! A check of a pickle's opcodes before candle's interpreter sees them.
//!
//! candle's `pickle::Stack` never runs anything: a GLOBAL only names a class
//! and REDUCE only records the call. What it does not guard against is a
//! hostile file's cost: it allocates a BINUNICODE's declared length before
//! reading it, clones a memo entry on every BINGET (so a few hundred bytes
//! can ask for exponential memory), recurses over nested objects, and its
//! LONG1 decoder overflows past 8 bytes. It also reads the protocol 0/1
//! DICT opcode as an empty dict. This pass walks the same opcodes, tracking
//! the size and depth of every stack item, and refuses such streams with a
//! reason before anything is allocated.

/// Most object nodes candle may clone out of the memo over one pickle.
const MAX_CLONED_NODES: u64 = 1 << 24;
/// Deepest nesting of objects (a state dict checkpoint is under 10).
const MAX_DEPTH: u32 = 200;

#[derive(Clone, Copy)]
enum Item {
    Mark,
    Obj { nodes: u64, depth: u32 },
}

/// What a pickle stream holds, found without building it.
#[derive(Debug)]
pub struct Scan {
    /// Bytes up to and including STOP.
    pub len: usize,
    /// Every GLOBAL, as `module.name`.
    pub globals: Vec<String>,
}

/// Names of the opcodes candle does not interpret, for the error message.
fn opcode_name(op: u8) -> Option<&'static str> {
    Some(match op {
        0x95 => "FRAME (pickle protocol 4+)",
        0x8c => "SHORT_BINUNICODE (pickle protocol 4+)",
        0x94 => "MEMOIZE (pickle protocol 4+)",
        0x93 => "STACK_GLOBAL (pickle protocol 4+)",
        0x8d => "BINUNICODE8 (pickle protocol 4+)",
        0x8e => "BINBYTES8 (pickle protocol 4+)",
        0x8f => "EMPTY_SET (pickle protocol 4+)",
        0x90 => "ADDITEMS (pickle protocol 4+)",
        0x91 => "FROZENSET (pickle protocol 4+)",
        0x92 => "NEWOBJ_EX (pickle protocol 4+)",
        0x96 => "BYTEARRAY8 (pickle protocol 5)",
        0x97 => "NEXT_BUFFER (pickle protocol 5)",
        0x98 => "READONLY_BUFFER (pickle protocol 5)",
        b'B' => "BINBYTES (pickle protocol 3)",
        b'C' => "SHORT_BINBYTES (pickle protocol 3)",
        b'd' => "DICT (pickle protocol 0/1)",
        b'l' => "LIST (pickle protocol 0/1)",
        b'I' | b'L' | b'F' | b'S' | b'V' | b'p' | b'g' | b'P' | b'i' | b'o' => {
            "a text-mode opcode (pickle protocol 0/1)"
        }
        b'T' | b'U' => "BINSTRING (a Python 2 str)",
        b'0' | b'1' | b'2' => "POP / POP_MARK / DUP",
        0x82..=0x84 => "EXT1/EXT2/EXT4 (copyreg extension registry)",
        0x8b => "LONG4",
        _ => return None,
    })
}

struct Scanner<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Item>,
    memo: std::collections::HashMap<u32, Item>,
    cloned: u64,
}

impl<'a> Scanner<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(format!(
                "the pickle is truncated: it ends inside an opcode at byte {}",
                self.pos
            ));
        };
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn le(&mut self, n: usize) -> Result<u64, String> {
        Ok(self.take(n)?.iter().rev().fold(0u64, |v, &b| (v << 8) | b as u64))
    }

    fn line(&mut self) -> Result<String, String> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return Err("the pickle is truncated inside a GLOBAL".into());
        };
        let s = String::from_utf8_lossy(&rest[..n])
            .trim_end_matches('\r')
            .to_string();
        self.pos += n + 1;
        Ok(s)
    }

    fn pop(&mut self) -> Result<(u64, u32), String> {
        match self.stack.pop() {
            Some(Item::Obj { nodes, depth }) => Ok((nodes, depth)),
            Some(Item::Mark) => Err(format!("malformed pickle: unexpected MARK at byte {}", self.pos)),
            None => Err(format!("malformed pickle: empty stack at byte {}", self.pos)),
        }
    }

    fn pop_n(&mut self, n: usize) -> Result<(u64, u32), String> {
        let (mut nodes, mut depth) = (0u64, 0u32);
        for _ in 0..n {
            let (w, d) = self.pop()?;
            nodes = nodes.saturating_add(w);
            depth = depth.max(d);
        }
        Ok((nodes, depth))
    }

    fn pop_mark(&mut self) -> Result<(u64, u32), String> {
        let (mut nodes, mut depth) = (0u64, 0u32);
        loop {
            match self.stack.pop() {
                Some(Item::Mark) => return Ok((nodes, depth)),
                Some(Item::Obj { nodes: w, depth: d }) => {
                    nodes = nodes.saturating_add(w);
                    depth = depth.max(d);
                }
                None => return Err(format!("malformed pickle: no MARK before byte {}", self.pos)),
            }
        }
    }

    fn push(&mut self, nodes: u64, depth: u32) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err(format!("objects nested deeper than {MAX_DEPTH} levels"));
        }
        self.stack.push(Item::Obj { nodes, depth });
        Ok(())
    }

    /// A container built from children of total size `nodes`, deepest `depth`.
    fn wrap(&mut self, (nodes, depth): (u64, u32)) -> Result<(), String> {
        self.push(nodes.saturating_add(1), depth + 1)
    }

    /// SETITEM(S) / APPEND(S): the children go into the item below them.
    fn add_to_last(&mut self, (nodes, depth): (u64, u32)) -> Result<(), String> {
        match self.stack.last_mut() {
            Some(Item::Obj { nodes: w, depth: d }) => {
                *w = w.saturating_add(nodes);
                *d = (*d).max(depth + 1);
                if *d > MAX_DEPTH {
                    return Err(format!("objects nested deeper than {MAX_DEPTH} levels"));
                }
                Ok(())
            }
            _ => Err(format!(
                "malformed pickle: nothing to add items to at byte {}",
                self.pos
            )),
        }
    }

    fn clone_cost(&mut self, item: Item) -> Result<(), String> {
        if let Item::Obj { nodes, .. } = item {
            self.cloned = self.cloned.saturating_add(nodes);
        }
        if self.cloned > MAX_CLONED_NODES {
            return Err(format!(
                "its memo references would copy more than {MAX_CLONED_NODES} objects \
                 (a pickle bomb, or far larger than any state dict)"
            ));
        }
        Ok(())
    }

    fn get(&mut self, id: u32) -> Result<(), String> {
        let item = *self
            .memo
            .get(&id)
            .ok_or_else(|| format!("malformed pickle: memo entry {id} is read before it is written"))?;
        self.clone_cost(item)?;
        self.stack.push(item);
        Ok(())
    }

    fn put(&mut self, id: u32) -> Result<(), String> {
        let item = *self
            .stack
            .last()
            .ok_or_else(|| format!("malformed pickle: empty stack at byte {}", self.pos))?;
        self.clone_cost(item)?;
        self.memo.insert(id, item);
        Ok(())
    }

    fn step(&mut self, globals: &mut Vec<String>) -> Result<bool, String> {
        let at = self.pos;
        let op = self.take(1)?[0];
        match op {
            0x80 => {
                self.take(1)?;
            }
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                globals.push(format!("{module}.{name}"));
                self.push(1, 0)?;
            }
            b'q' => {
                let id = self.le(1)? as u32;
                self.put(id)?
            }
            b'r' => {
                let id = self.le(4)? as u32;
                self.put(id)?
            }
            b'h' => {
                let id = self.le(1)? as u32;
                self.get(id)?
            }
            b'j' => {
                let id = self.le(4)? as u32;
                self.get(id)?
            }
            b'X' => {
                let n = self.le(4)? as usize;
                self.take(n)?;
                self.push(1, 0)?;
            }
            b'J' | b'K' | b'M' | b'G' => {
                self.take(match op {
                    b'J' => 4,
                    b'K' => 1,
                    b'M' => 2,
                    _ => 8,
                })?;
                self.push(1, 0)?;
            }
            0x8a => {
                let n = self.le(1)? as usize;
                if n > 8 {
                    return Err(format!(
                        "an integer of {n} bytes at byte {at} (more than 64 bits)"
                    ));
                }
                self.take(n)?;
                self.push(1, 0)?;
            }
            b')' | b'N' | 0x88 | 0x89 | b'}' | b']' => self.push(1, 0)?,
            b'(' => self.stack.push(Item::Mark),
            b't' => {
                let c = self.pop_mark()?;
                self.wrap(c)?
            }
            0x85..=0x87 => {
                let c = self.pop_n((op - 0x84) as usize)?;
                self.wrap(c)?
            }
            b'Q' => {
                let c = self.pop()?;
                self.wrap(c)?
            }
            b'R' | b'b' | 0x81 => {
                let c = self.pop_n(2)?;
                self.wrap(c)?
            }
            b's' => {
                let c = self.pop_n(2)?;
                self.add_to_last(c)?
            }
            b'a' => {
                let c = self.pop()?;
                self.add_to_last(c)?
            }
            b'u' | b'e' => {
                let c = self.pop_mark()?;
                self.add_to_last(c)?
            }
            b'.' => return Ok(true),
            _ => {
                return Err(match opcode_name(op) {
                    Some(name) => format!(
                        "it uses pickle opcode 0x{op:02x} {name} at byte {at}, which candle's \
                         reader does not interpret (torch.save writes protocol 2 by default: \
                         re-save without pickle_protocol)"
                    ),
                    None => format!("byte 0x{op:02x} at {at} is not a pickle opcode"),
                })
            }
        }
        Ok(false)
    }
}

/// Walk one pickle stream (up to its STOP) at the start of `data`.
pub fn scan(data: &[u8]) -> Result<Scan, String> {
    let mut s = Scanner {
        data,
        pos: 0,
        stack: Vec::new(),
        memo: Default::default(),
        cloned: 0,
    };
    let mut globals = Vec::new();
    loop {
        if s.pos >= data.len() {
            return Err(format!(
                "the pickle is truncated: {} bytes and no STOP opcode",
                data.len()
            ));
        }
        if s.step(&mut globals)? {
            break;
        }
    }
    if s.stack.len() != 1 || matches!(s.stack[0], Item::Mark) {
        return Err(format!(
            "malformed pickle: {} items left on the stack at STOP",
            s.stack.len()
        ));
    }
    Ok(Scan { len: s.pos, globals })
}

#[cfg(test)]
mod tests {
    use super::scan;

    #[test]
    fn a_memo_bomb_is_refused_before_candle_clones_it() {
        // [] then 40 times: put 0, get 0, get 0, tuple2 -> 2^40 nodes.
        let mut p = vec![0x80, 2, b']'];
        for _ in 0..40 {
            p.extend_from_slice(&[b'q', 0, b'h', 0, 0x86]);
        }
        p.push(b'.');
        let err = scan(&p).unwrap_err();
        assert!(err.contains("pickle bomb"), "{err}");
    }

    #[test]
    fn deep_nesting_long_ints_and_huge_strings_are_refused() {
        let mut deep = vec![0x80, 2, b'N'];
        deep.extend(std::iter::repeat_n(0x85, 1000));
        deep.push(b'.');
        assert!(scan(&deep).unwrap_err().contains("nested deeper"));
        let long = [0x80, 2, 0x8a, 10, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, b'.'];
        assert!(scan(&long).unwrap_err().contains("more than 64 bits"));
        let huge = [0x80, 2, b'X', 0xff, 0xff, 0xff, 0x7f, b'a', b'.'];
        assert!(scan(&huge).unwrap_err().contains("truncated"));
        let proto4 = [0x80, 4, 0x95, 0, 0, 0, 0, 0, 0, 0, 0, b'.'];
        assert!(scan(&proto4).unwrap_err().contains("FRAME"));
    }
}
